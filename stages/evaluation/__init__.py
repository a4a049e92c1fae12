"""Evaluation: depth metrics and the protocol (``metrics``), exposure regions (``regions``),
the protocol runner (``protocol``), sanity reference predictors (``sanity``) and the results
report's tables and figures (``report``).

Submodules are imported explicitly (``from stages.evaluation import metrics``)."""
