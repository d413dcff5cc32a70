"""Deployment planning (``tasknet plan``): which cut, which message size and kind meet a robot's link, rate,
latency, on-chip and accuracy constraints, found without training every candidate.

One module per concept: ``constraints`` (the user's constraints, parsed once; torch-free), ``costing``
(every candidate costed with no training, infeasible ones dropped with their reasons), ``wire`` (bytes per
message as sent: int8 frames, or entropy-coded blocks where those do not fit), ``search``
(successive halving, smallest messages first), ``trainer`` (candidates trained as sweep points), ``choice``
(the reason line, the frontier, the binding constraint), ``report`` (table, CSV, JSON, plot) and ``plan``
(the whole command).  In the data flow it sits after training and before export: it uses train, bench, check
and export; only the CLI (and benchmarks) use it.  Not to be confused with :mod:`tasknet_edge.planning`
(MPNet motion planning).
"""
