"""Night-image operators: classical baselines (``classical``), the self-supervised
illumination estimator SIE (``sie``: network, loss, enhancement), the loss masks (``masks``:
M_h, M_uc) and the blind-spot denoiser (``denoiser``: network, loss, inference). Their
training tasks live with the other methods (:mod:`stages.methods.auxiliary.sie`,
:mod:`stages.methods.auxiliary.denoiser`).

Submodules are imported explicitly (``from stages.enhance import classical``) so importing
the package pulls in nothing heavy."""
