"""Diagnostics computed from ground truth alone (``python -m buol.diagnostics.scale``)."""
