"""The diagnosis scripts behind docs/experiments/: each reads trained models or evaluation runs from a run folder and
measures one question (how the proposal's samples grasp, how a predictor ranks them, what the planner's first replan
chooses between). Run one as `python -m gvf.experiments.NAME --help`; each page of docs/experiments/ opens with the
commands that made its figures. The benchmarks a user runs without a trained model are in benchmarks/ (`make bench`).
"""
