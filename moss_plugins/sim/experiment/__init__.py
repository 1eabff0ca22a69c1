"""The simulation experiment (`moss experiment`): the paper's tables re-run in robosuite.

    results   the results file (EvalResult rows, moss.results/1)
    stats     Wilson intervals, Fisher exact tests, Holm correction, seed pooling
    summary   a results table's statistics: pooled cells, averages, reference comparisons
    tables    Markdown tables (success, failure reasons, decision accuracy)
    plots     PNG figures (success bars, measured vs predicted signal, attention)
    report    the report files of a table and of a whole experiment
    runner    config loading and the resumable collect -> train -> evaluate -> report pipeline
    command   the `moss experiment` and `moss results` commands
"""
