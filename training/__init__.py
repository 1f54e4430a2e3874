"""Policy training on the epcjax environments (issue 5: not built yet)."""
