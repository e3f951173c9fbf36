"""Experiments (not CI, not ``make bench``): each decided before it ran, its protocol in the
module docstring, its results stored beside it and written up in ``docs/experiments/``.

Moved from ``bench/`` in issue 29 (the old module names are the ones earlier notes cite):

- ``archs`` (was ``bench.exp_archs``): networks, label sampling, many frames (issue 16);
  ``probes`` (was ``bench.probes``) holds its probes that need no training.
- ``comparisons`` (was ``bench.experiments``): training geometry and three labels (14, 15).
- ``estimator_vs_networks`` (was ``bench.exp_estimator``): the estimator against the networks.
- ``euroc_stream`` (was ``bench.exp_euroc_stream``): a parked EuRoC rig with a drift.
- ``long`` (was ``bench.long``): CalQNet trained to convergence on CPU, the ORB-SLAM3 trials.
- ``pages``: the result sections of the ``docs/experiments`` pages from the stored results.
"""
