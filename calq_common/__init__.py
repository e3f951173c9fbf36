"""calq_common: what both calq packages share and nothing else: the user-error types
(:mod:`.errors`) and the one-line CLI exit (:mod:`.cli`), atomic writes (:mod:`.atomic`), image
files (:mod:`.images`), pure pixel operations (:mod:`.pixels`) and the one progress type
(:mod:`.progress`)."""
