"""`tokenbench run`: evaluate a grid of (reducer, budget, track, run) cells and report on them.

    grid.py            RunConfig (what a run means; its hash names the output directory's results) and Cell
    results.py         the results schema (SCHEMA), append-only JSON-lines logs, atomic CSV, resume
    evaluate.py        the cell evaluator that joins sim, model/agent, train and cost; the cost adapter
    executor_local.py  a local process pool (each worker loads the model once, evaluates many cells)
    executor_ray.py    the same on Ray actors (optional extra: pip install 'tokenbench[ray]')
    driver.py          the run itself: validate, prepare, cost phase, closed-loop phase, derived files
    report.py          report.md from results.csv alone (tables mirroring SToRM's Tables I-V)
    plots.py           matplotlib PNGs (Pareto front, budget sweep, predictor complexity, kept tokens)
    paper_tables.py    the SToRM paper's published numbers, clearly labelled as the paper's

The paper (SToRM, arXiv 2602.11656, §IV) reports every metric as the mean over three runs on
LangAuto; a run here is one pass over a track's routes with traffic seed `seed + run`.
"""
