"""Evaluation (docs/spec.md §7): predictors, trajectory metrics, eval.csv/eval.json and figures."""

from ltsgns_pyro.evaluate.baseline_predictor import BaselineTaskPredictor
from ltsgns_pyro.evaluate.evaluation import EvalResult, evaluate, read_rows, write_results
from ltsgns_pyro.evaluate.metrics import interval_coverage, last_step_mse, mse_over_time, rollout_mse
from ltsgns_pyro.evaluate.predictor import LTSGNSPredictor, NothingMovesPredictor, Prediction, Predictor

__all__ = [
    "BaselineTaskPredictor",
    "EvalResult",
    "LTSGNSPredictor",
    "NothingMovesPredictor",
    "Prediction",
    "Predictor",
    "evaluate",
    "interval_coverage",
    "last_step_mse",
    "mse_over_time",
    "read_rows",
    "rollout_mse",
    "write_results",
]
