"""libLLVM discovery and Mitsuba variant choice: the one place that imports Mitsuba.

drjit's LLVM backend aborts the process with old libLLVM builds (Debian's 15:
``Cannot select ... fminimum``), so before Mitsuba is imported we point
``DRJIT_LIBLLVM_PATH`` at a libLLVM >= 16 unless the user already chose one.

Variant choice, in order: ``set_variant(...)`` called by the program, the
``PONYMITSUBA_VARIANT`` environment variable, then ``DEFAULT_VARIANT``.
``cuda_ad_rgb`` is used only when asked for, and fails clearly when there is no
CUDA device.
"""

from __future__ import annotations

import ctypes
import glob
import os
import re
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

from ponymitsuba.errors import BackendError

DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
MIN_LLVM_MAJOR = 16
LLVM_ENV = "DRJIT_LIBLLVM_PATH"
VARIANT_ENV = "PONYMITSUBA_VARIANT"

_INSTALL_HINT = (
    "install libLLVM 16 or newer (Debian/Ubuntu: `sudo apt-get install libllvm19`; "
    "macOS: `brew install llvm`) or set DRJIT_LIBLLVM_PATH to the full path of a "
    "libLLVM >= 16 shared library"
)

_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
    "/usr/local/opt/llvm/lib/libLLVM*.dylib",
)

_requested_variant: str | None = None


def llvm_major_version(path: str) -> int | None:
    """The major version encoded in a libLLVM file name, or None.

    Handles ``libLLVM.so.19.1``, ``libLLVM-19.so``, ``libLLVM-17.0.6.so`` and
    ``/usr/lib/llvm-18/lib/libLLVM.so``.
    """
    name = os.path.basename(path)
    for pattern in (r"libLLVM[-.]?(\d+)", r"libLLVM\.so\.(\d+)", r"libLLVM\.(\d+)\.dylib"):
        match = re.search(pattern, name)
        if match:
            return int(match.group(1))
    match = re.search(r"llvm-(\d+)", path)
    return int(match.group(1)) if match else None


def _ldconfig_candidates() -> list[str]:
    try:
        out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return re.findall(r"=>\s*(\S*libLLVM\S*)", out)


def find_libllvm(min_major: int = MIN_LLVM_MAJOR) -> str | None:
    """The newest loadable libLLVM with major version >= `min_major`, or None."""
    candidates: set[str] = set(_ldconfig_candidates())
    for pattern in _SEARCH_GLOBS:
        candidates.update(glob.glob(pattern))
    versioned = []
    for path in candidates:
        major = llvm_major_version(path)
        if major is not None and major >= min_major and os.path.isfile(path):
            versioned.append((major, len(path), path))
    # Newest major first; among equals prefer the shortest (canonical) name.
    for _, _, path in sorted(versioned, key=lambda item: (-item[0], item[1])):
        try:
            ctypes.CDLL(path)
        except OSError:
            continue
        return path
    return None


def ensure_libllvm() -> str:
    """Make sure DRJIT_LIBLLVM_PATH names a usable libLLVM >= 16 and return it.

    A path the user set is respected (but checked); otherwise one is searched for.
    """
    user_path = os.environ.get(LLVM_ENV)
    if user_path:
        if not os.path.isfile(user_path):
            raise BackendError(f"{LLVM_ENV}={user_path} does not exist; {_INSTALL_HINT}")
        major = llvm_major_version(user_path)
        if major is not None and major < MIN_LLVM_MAJOR:
            raise BackendError(
                f"{LLVM_ENV}={user_path} is libLLVM {major}, which crashes drjit's LLVM backend; {_INSTALL_HINT}"
            )
        return user_path
    found = find_libllvm()
    if found is None:
        raise BackendError(f"no libLLVM >= {MIN_LLVM_MAJOR} found for Mitsuba's LLVM backend: {_INSTALL_HINT}")
    os.environ[LLVM_ENV] = found
    return found


def set_variant(variant: str) -> None:
    """Choose the Mitsuba variant for this process (before the first render)."""
    global _requested_variant
    if variant not in SUPPORTED_VARIANTS:
        raise BackendError(f"unsupported Mitsuba variant {variant!r}; choose one of {SUPPORTED_VARIANTS}")
    _requested_variant = variant
    import sys

    if "mitsuba" in sys.modules:  # already loaded: switch now
        _activate(variant)


def chosen_variant() -> str:
    variant = _requested_variant or os.environ.get(VARIANT_ENV) or DEFAULT_VARIANT
    if variant not in SUPPORTED_VARIANTS:
        raise BackendError(f"{VARIANT_ENV}={variant!r} is not one of {SUPPORTED_VARIANTS}")
    return variant


def _activate(variant: str) -> ModuleType:
    if variant.startswith("llvm"):
        ensure_libllvm()
    import mitsuba as mi

    if variant not in mi.variants():
        raise BackendError(f"Mitsuba build lacks variant {variant!r}; it has {mi.variants()}")
    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except Exception as exc:  # drjit raises plain RuntimeError/ImportError without a device
            hint = " (no CUDA device or driver here?)" if variant.startswith("cuda") else ""
            raise BackendError(f"cannot activate Mitsuba variant {variant!r}{hint}: {exc}") from exc
    return mi


def mitsuba() -> ModuleType:
    """The `mitsuba` module with the chosen variant active; use instead of `import mitsuba`."""
    return _activate(chosen_variant())


def cuda_available() -> bool:
    """Whether `cuda_ad_rgb` can run here (tries to activate it, then restores)."""
    import mitsuba as mi

    previous = mi.variant()
    try:
        mi.set_variant("cuda_ad_rgb")
        return True
    except Exception:
        return False
    finally:
        if previous:
            mi.set_variant(previous)


@contextmanager
def kernel_threads(count: int | None) -> Iterator[None]:
    """Run drjit's LLVM kernels on `count` threads inside the block (None: leave the pool as it is).

    Why one thread: a render's atomic adds (in the backward pass the gradients of many pixels into
    one vertex; some in the shaded forward too: one thread for the backward alone did not make a
    shaded fit repeat) come from several threads in a varying order, so the float sums (and every
    step after them) differ between runs of the same seed in the 4th-7th digit. On one thread the
    order is fixed and a run is bit-identical to the next. The CUDA variant's atomics are not
    ordered by this.
    """
    if count is None:
        yield
        return
    if int(count) < 1:
        raise BackendError(f"kernel_threads: count must be >= 1, got {count}")
    mitsuba()  # loads drjit with libLLVM found
    import drjit as dr

    previous = dr.thread_count()
    dr.set_thread_count(int(count))
    try:
        yield
    finally:
        dr.set_thread_count(previous)
