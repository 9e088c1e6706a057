"""The benchmarks: one script per measurement, each run from the repository root as
``python -m experiments.bench_x [--quick]`` (``--quick`` a smoke run of every code
path, written to a git-ignored ``*_quick.json``), each writing one JSON under
``experiments/results/`` with the machine it ran on (`experiments._machine`). What the
scripts share is one library of private modules behind `experiments._common`; the
README's tables are written from the JSON by ``python -m experiments.report``.
"""
