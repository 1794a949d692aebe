"""Evaluation: closed-loop runner, the paper's metrics, reports."""
