"""The results experiments (docs/method.md §11): collect towns with the agent, train one learner per table row
and seed, evaluate on held-out towns and real OSM cities, and write docs/RESULTS.md with its plots.

    python -m tools.experiments run --profile smoke|cpu|paper [--device cuda] [--only ROW,ROW] [--seeds N]
    python -m tools.experiments report --profile cpu

Everything a run makes goes under runs/experiments/<profile>/ (not in git); only docs/RESULTS.md and
the PNGs under docs/results/ are committed.
"""
