"""calq_common: what both calq packages share and nothing else: the user-error types and the
one-line CLI exit (:mod:`.errors`), atomic writes (:mod:`.atomic`), image files
(:mod:`.images`) and the one progress type (:mod:`.progress`)."""
