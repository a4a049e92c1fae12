"""RNW (Wang et al., ICCV 2021, "Regularizing Nighttime Weirdness") as a task of the
training engine: ``method: rnw``.

MonoDepth2 (:class:`~stages.methods.depth.md2.Monodepth2Task`) on MCIE-enhanced frames
(``input_enhancement: mcie``), with RNW's static mask on the identity errors
(``loss.static_mask``) and a daytime depth prior through a GAN (docs/method.md sections 2 and 4):

* the *frozen* day depth net (the ``train_day`` model) predicts disparities on unpaired day
  frames (``batch["day_color"]``): the real samples;
* a PatchGAN discriminator D sees [row map, column map, disp / mean(disp)] at scale 0;
* G (depth + pose) minimises ``depth loss + gan_weight * LSGAN(D(night disp), real)``;
* D minimises ``gan_weight * (LSGAN(D(day disp), real) + LSGAN(D(pool(night disp)), fake))``,
  the night disparities drawn through a pool of 50 past fakes (detached).

The engine steps G first, then evaluates D's loss (a callable) and steps D.
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import nn

from stages.depth.discriminator import ImagePool, PatchDiscriminator, lsgan_loss, position_disparity_input
from stages.depth.nets import DepthNet
from stages.methods.upstream_checkpoints import PathLike, load_day_prior
from stages.methods.train_stage_config import TrainStageConfig
from stages.methods.depth.md2 import Monodepth2Task
from stages.methods.registry import register


@register("rnw")
class RNWTask(Monodepth2Task):
    """Modules: "depth", "pose", "disc" (trained), "day_prior" (frozen), ["denoiser"]
    (frozen). Optimisers "G" (depth + pose) then "D" (disc).

    Args:
        cfg: the stage config (``cfg.loss.gan_weight`` > 0).
        day_prior: the trained day depth net (any architecture); frozen here.
        **kwargs: see :class:`Monodepth2Task`.

    Batch: as MD2 plus "day_color" (B, 3, H, W) in [0, 1], an unpaired day frame per sample.
    """

    # D is called in G's step (through the adversarial term) and in its own; the safe setting
    ddp_find_unused_parameters = True

    def __init__(self, cfg: TrainStageConfig, *, day_prior: DepthNet | None, **kwargs: Any):
        super().__init__(cfg, **kwargs)
        if cfg.loss.gan_weight > 0 and day_prior is None:
            raise ValueError(f"method {cfg.method!r} with loss.gan_weight > 0 needs the day depth prior "
                             "(the train_day checkpoint)")
        self.day_prior = day_prior if cfg.loss.gan_weight > 0 else None
        self.disc = PatchDiscriminator(3, cfg.model.disc_width) if self.day_prior is not None else None
        self.pool = ImagePool(cfg.model.pool_size, seed=cfg.engine.seed)
        self._prior_fast: nn.Module | None = None

    @classmethod
    def uses_day_frames(cls, cfg: TrainStageConfig) -> bool:
        """The GAN prior (unless ``loss.gan_weight`` is 0) reads unpaired day frames."""
        return cfg.loss.gan_weight > 0

    @classmethod
    def checkpoint_needs(cls, cfg: TrainStageConfig) -> dict[str, str]:
        needs = super().checkpoint_needs(cfg)
        if cls.uses_day_frames(cfg):
            needs.setdefault("day", f"method {cfg.method!r} needs the frozen day depth prior (or set "
                                    "loss.gan_weight: 0)")
        return needs

    @classmethod
    def build_parts(cls, cfg: TrainStageConfig, files: Mapping[str, PathLike]) -> dict[str, Any]:
        """MD2's parts, then the frozen day prior (when the GAN is on)."""
        parts = super().build_parts(cfg, files)
        parts["day_prior"] = load_day_prior(files.get("day"))[0] if cls.uses_day_frames(cfg) else None
        return parts

    def modules(self) -> dict[str, nn.Module]:
        mods = super().modules()
        if self.day_prior is not None:
            mods["disc"] = self.disc  # type: ignore[assignment]
            mods["day_prior"] = self.day_prior
        return mods

    def frozen_modules(self) -> set[str]:
        return super().frozen_modules() | ({"day_prior"} if self.day_prior is not None else set())

    def param_groups(self) -> dict[str, list[dict]]:
        groups = super().param_groups()
        if self.disc is not None:
            groups["D"] = [{"params": list(self.disc.parameters()), "name": "disc"}]
        return groups

    def optimizer_order(self) -> list[str]:
        return ["G", "D"] if self.disc is not None else ["G"]

    def setup(self, device: torch.device) -> None:
        super().setup(device)
        self._prior_fast = None  # rebuilt from the (restored) prior on first use

    def extra_state(self) -> dict:
        return {**super().extra_state(), "pool": self.pool.state_dict()}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        super().load_extra_state(state)
        if "pool" in state:
            self.pool.load_state_dict(state["pool"])

    @torch.no_grad()
    def prior_disparity(self, day_color: torch.Tensor) -> torch.Tensor:
        """The frozen day net's scale-0 disparity (B, 1, H, W) on day frames (B, 3, H, W),
        through its inference copy (BatchNorm folded, scale 0 only: the same function)."""
        if self._prior_fast is None:
            cpu = day_color.device.type == "cpu"
            # the prior already sits on the training device; its copy is made there
            self._prior_fast = self.day_prior.fuse_for_inference((0,), channels_last=cpu, prepack=cpu)  # type: ignore[union-attr]
        return self._prior_fast(day_color.float())[0].to(day_color.dtype)

    def gan_terms(self, night_disp: torch.Tensor, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Any, dict]:
        """(G's weighted GAN loss, D's loss callable, logs) for the scale-0 night disparity."""
        if "day_color" not in batch:
            raise KeyError(f"method {self.cfg.method!r} needs batch['day_color'] (unpaired day frames: "
                           f"data.day_split = '{self.cfg.data.day_split}')")
        weight = self.cfg.loss.gan_weight
        disc = self.nets["disc"]
        real_disp = self.prior_disparity(batch["day_color"])
        g_adv = lsgan_loss(disc(position_disparity_input(night_disp)), True)
        fake = night_disp.detach()

        def d_loss() -> torch.Tensor:
            pooled = self.pool.query(fake)
            # one forward for real and fake (InstanceNorm is per sample, so this equals two
            # forwards, and a DDP-wrapped D sees one forward per backward)
            scores = disc(position_disparity_input(torch.cat([real_disp, pooled], dim=0)))
            real, fake_scores = scores.split([real_disp.shape[0], pooled.shape[0]], dim=0)
            return weight * (lsgan_loss(real, True) + lsgan_loss(fake_scores, False))

        return weight * g_adv, d_loss, {"gan_g": g_adv.detach()}

    def training_step(self, batch: Mapping[str, Any], step: int) -> dict[str, Any]:
        prep = self.prepare(batch)
        d = self.depth_loss(prep, batch)
        logs = {k: v for k, v in d.items() if k not in ("loss", "disps")}
        g = d["loss"]
        out: dict[str, Any] = {}
        if self.disc is not None:
            g_adv, d_loss, gan_logs = self.gan_terms(d["disps"][0], batch)  # type: ignore[index]
            g = g + g_adv
            out["D"] = d_loss
            logs.update(gan_logs)
        extra, extra_logs = self.extra_generator_loss(prep, batch)
        if extra is not None:
            g = g + extra
        logs.update(extra_logs)
        out.update({"G": g, "depth_loss": d["loss"].detach(), **logs})
        return out

    def extra_generator_loss(self, prep: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor | None, dict]:
        """Hook for losses added to G (STEPS: the SIE loss)."""
        return None, {}
