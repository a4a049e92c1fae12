"""The same SynthNight bytes on every x86-64 CPU type: render processes with every library's
SIMD dispatch pinned to the x86-64 baseline, and the manifest of the rendered files' hashes.

Why: numpy's transcendental ufuncs (exp, log, sin, cos, power, arctan2, ...) dispatch at run time
to AVX2 / FMA3 / AVX512 kernels with other rounding than the baseline loops, glibc's libm picks
FMA or AVX2 variants of exp / log / pow / sin / cos, OpenCV dispatches GaussianBlur, resize,
warpAffine and remap to SSE4 / AVX2 / AVX512 paths, and OpenBLAS picks its kernels by core
type. Rounding that differs in the last bit moves a value across a uint8 or float32 step now
and then, so a frame rendered on a Zen 1 and on a Zen 5 host differed in a few bytes. The
render processes therefore start (spawned, so that the settings hold from the first import)
with:

* ``NPY_DISABLE_CPU_FEATURES``: every dispatch target of this numpy build (its baseline, SSE to
  SSE3, is left: every x86-64 CPU has it);
* ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA,...``: libm takes its SSE2 variants (names of
  glibc 2.26-2.32 and of 2.33 on, unknown names being ignored);
* ``OPENBLAS_CORETYPE=Prescott`` and one BLAS / OpenMP thread: the same kernels and sum order;
* ``ATEN_CPU_CAPABILITY=default``: torch (imported with stages.imaging) without AVX2 / AVX512;
* ``cv2.setUseOptimized(False)`` and one OpenCV thread, in the process initialiser.

What is left: the baseline code of these pinned library versions and of the host's glibc (whose
libm may differ between glibc versions). The manifest (``manifest.json`` beside this module)
holds the sha256 of every file the default profile's ``generate`` writes; ``generate`` checks
it after rendering when its params are the manifest's.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

MANIFEST = Path(__file__).with_name("manifest.json")
#: generate params that do not change the dataset's bytes (only speed or the figures)
NOT_IN_BYTES = ("workers", "contact_rows", "realism_stride")
_GLIBC_HWCAPS = "glibc.cpu.hwcaps=-AVX512F_Usable,-AVX2_Usable,-FMA_Usable,-FMA4_Usable,-AVX_Usable," \
                "-AVX512F,-AVX2,-FMA,-FMA4,-AVX"


class RenderMismatch(RuntimeError):
    """A rendered file's hash is not the manifest's."""


def numpy_dispatch_targets() -> list[str]:
    """The CPU features this numpy build dispatches to beyond its baseline (e.g. AVX2, AVX512F)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    return list(__cpu_dispatch__)


def baseline_environment() -> dict[str, str]:
    """The environment variables of a render process (module docstring)."""
    return {
        "NPY_DISABLE_CPU_FEATURES": " ".join(numpy_dispatch_targets()),
        "GLIBC_TUNABLES": _GLIBC_HWCAPS,
        "OPENBLAS_CORETYPE": "Prescott",
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "ATEN_CPU_CAPABILITY": "default",
    }


@contextlib.contextmanager
def baseline_spawn_environment() -> Iterator[None]:
    """``os.environ`` with :func:`baseline_environment` while processes are spawned (they copy it
    at start), restored afterwards."""
    saved = {k: os.environ.get(k) for k in baseline_environment()}
    os.environ.update(baseline_environment())
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def pin_render_process() -> None:
    """Initialiser of a render process: OpenCV without its dispatched paths, one thread; then a
    check that numpy came up without its dispatch targets (the environment held at import).

    Raises:
        RuntimeError: numpy has a dispatched feature on (the process did not start with
            :func:`baseline_environment`).
    """
    import cv2
    from numpy._core._multiarray_umath import __cpu_features__

    cv2.setUseOptimized(False)
    cv2.setNumThreads(1)
    on = [f for f in numpy_dispatch_targets() if __cpu_features__.get(f)]
    if on:
        raise RuntimeError(f"render process: numpy dispatches to {on}; it must start with "
                           "stages.datasets.synthnight.determinism.baseline_environment()")


def dispatch_state() -> dict[str, Any]:
    """What this process dispatches to: numpy's features on, OpenCV's ``useOptimized()``."""
    import cv2
    from numpy._core._multiarray_umath import __cpu_features__

    return {"numpy": sorted(f for f in numpy_dispatch_targets() if __cpu_features__.get(f)),
            "opencv_optimized": bool(cv2.useOptimized())}


def file_hashes(root: str | os.PathLike) -> dict[str, str]:
    """sha256 of every file under ``root``, keyed by its path relative to ``root`` (POSIX)."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def byte_params(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The generate params that decide the dataset's bytes (``cfg`` without :data:`NOT_IN_BYTES`),
    JSON-shaped (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items() if k not in NOT_IN_BYTES}


def write_manifest(root: str | os.PathLike, cfg: Mapping[str, Any], path: str | os.PathLike = MANIFEST) -> dict:
    """Write the manifest of the dataset rendered in ``root`` with generate params ``cfg``."""
    from stages import io

    data = {"generate": byte_params(cfg), "files": file_hashes(root)}
    io.write_json(path, data)
    return data


def check_manifest(root: str | os.PathLike, cfg: Mapping[str, Any], path: str | os.PathLike = MANIFEST) -> str:
    """Compare the dataset in ``root`` with the manifest when ``cfg`` has the manifest's params.

    Returns:
        a one-line note: checked (how many files), or why not (no manifest, other params).

    Raises:
        RenderMismatch: a file missing, extra or with another hash; the message names the first
            and what it means.
    """
    from stages import io

    path = Path(path)
    if not path.is_file():
        return f"generate: no manifest {path}: the rendered bytes are not checked"
    manifest = io.read_json(path)
    want = manifest["generate"]
    got = byte_params(cfg)
    if got != want:
        keys = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        return f"generate: params {keys} differ from {path.name}'s: the rendered bytes are not checked"
    found = file_hashes(root)
    files = manifest["files"]
    bad = sorted(k for k in set(files) | set(found) if files.get(k) != found.get(k))
    if bad:
        first = bad[0]
        what = ("is missing" if first not in found else "is not in the manifest" if first not in files
                else f"has sha256 {found[first][:12]}, the manifest {files[first][:12]}")
        raise RenderMismatch(
            f"generate: {Path(root) / first} {what} ({len(bad)} of {len(files)} files differ from {path}): this "
            "host rendered another test set than the committed one, so its scores are not comparable with the "
            "committed run's")
    return f"generate: all {len(files)} files match {path.name}"
