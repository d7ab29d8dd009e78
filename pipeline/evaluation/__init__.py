"""Scoring by the rules of docs/EVALUATION.md: the methods, the metrics, the verdict."""
