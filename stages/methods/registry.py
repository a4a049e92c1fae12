"""The method registry: ``method`` name -> the task class that owns it.

Every trained stage names its method in the ``method`` key of its params section
(``md2``, ``rnw``, ``steps``, ``sie``, ``denoiser``, ...). Each method module registers its
task class once, with :func:`register`, under the module's own name (``methods/depth/md2.py``
registers ``md2``; tests/test_methods_tasks.py holds it); :func:`method_class` looks it up.
The modules of the package and its subpackages (``depth/``: the depth methods, ``auxiliary/``:
the networks trained alone) are imported on the first look-up, so adding a method is one
module plus a params section: nothing else lists the methods.

A registered class is a training-engine task (:class:`stages.training.TaskBase`) that also
answers, without being built, for its stage config ``cfg``:

=============================  ==========================================================
``is_depth``                   a depth method (validated on depth GT, has a predictor)
``validate_config(cfg, sec)``  the method's own checks on the whole stage config
``checkpoint_needs(cfg)``      {kind: why} of the checkpoints :meth:`build` needs, kinds
                               from :data:`~stages.methods.upstream_checkpoints.CHECKPOINT_STAGES`
``build(cfg, files, proto)``   the task, its checkpoints loaded (``files``: kind -> path)
``uses_day_frames(cfg)``       its batches need unpaired day frames (the GAN prior)
``train_frame_ids(cfg)``       frame ids of its training samples, 0 first
=============================  ==========================================================

and, for depth methods, the inference both validation and :class:`~stages.methods.Predictor`
run: ``inference_modules(cfg)`` (the modules a checkpoint must provide) and
``frame0(cfg, nets, color, with_mask)`` (see :class:`~stages.methods.depth.md2.Monodepth2Task`).
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Callable, TypeVar

from stages.config import ConfigError

T = TypeVar("T", bound=type)

_REGISTRY: dict[str, type] = {}
_discovered = False


def register(name: str) -> Callable[[T], T]:
    """Class decorator: ``@register("md2")`` makes ``method: md2`` build this class (stored as
    the class attribute ``method_name``). A name can be registered once."""

    def deco(cls: T) -> T:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"method {name!r} is registered twice: {_REGISTRY[name].__qualname__} and "
                             f"{cls.__qualname__}")
        cls.method_name = name  # type: ignore[attr-defined]
        _REGISTRY[name] = cls
        return cls

    return deco


def _discover() -> None:
    """Import every module of :mod:`stages.methods` and its subpackages once, so each registers
    its method."""
    global _discovered
    if _discovered:
        return
    import stages.methods as package

    for info in pkgutil.walk_packages(package.__path__, prefix=f"{package.__name__}."):
        importlib.import_module(info.name)
    _discovered = True


def method_names() -> tuple[str, ...]:
    """Every registered method, sorted."""
    _discover()
    return tuple(sorted(_REGISTRY))


def method_class(name: str, where: str = "method") -> type:
    """The task class registered as ``name``.

    Raises:
        ConfigError: an unknown name, naming ``where`` and the registered methods.
    """
    _discover()
    if name not in _REGISTRY:
        raise ConfigError(f"{where}: {name!r} is not a method; registered: {list(method_names())}")
    return _REGISTRY[name]
