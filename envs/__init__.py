"""Gymnasium environments around the epcjax plant (issue 5: not built yet)."""
