"""``pumhil campaign SPEC.yaml``: Monte Carlo and grid sweeps of the offline simulation.

spec.py (the YAML, validated into a :class:`~pumhil.offline.campaign.spec.CampaignSpec`),
draws.py (the Monte Carlo draws: pure functions), plan.py (the spec expanded into runs, each
run's stage, truth and experiment built and validated before any simulation), runner.py (one
run: the simulation and its eq (33) metrics), executors.py (all runs: a process pool on this
machine or a Dask cluster), table.py (the results table, CSV), plots.py (the summary figures),
cli.py (the command).
"""
