"""Applications on trained checkpoints: ``nightsteps-predict`` (:mod:`~stages.apps.predict`)
and the helpers of the walkthrough notebook (:mod:`~stages.apps.walkthrough`)."""
