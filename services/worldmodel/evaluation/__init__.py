"""Evaluation of world models: test-split metrics, paper-shaped tables, figures, GBND sweep, full rebuild."""
