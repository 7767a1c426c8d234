"""Scoring predictions with the paper's metrics and writing the reports."""
