"""Night-image enhancement: classical baselines (``classical``), the self-supervised
illumination estimator SIE, the loss masks (``masks``: M_h, M_uc) and the denoiser.

Submodules are imported explicitly (``from stages.enhance import classical``) so importing
the package pulls in nothing heavy."""
