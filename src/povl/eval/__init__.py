"""Prediction evaluation: RMSE (at-step and cumulative), ADE, FDE, NLL, tables and figures."""

from povl.eval.evaluate import evaluate, markdown_table
from povl.eval.metrics import ade_fde, gaussian_nll, rmse_at_step, rmse_cumulative

__all__ = ["ade_fde", "evaluate", "gaussian_nll", "markdown_table", "rmse_at_step", "rmse_cumulative"]
