"""Baselines and cross-checks held against CHDDP (SPEC 6): kinodynamic RRT (OMPL) and the MIQP
transcription (Drake + SCIP). They score their trajectories with :mod:`chddp_opt.evaluation`, the
same objective and exact collision check as the pipeline, and return :class:`chddp_opt.result.Result`.
"""
