"""libLLVM discovery and variant choice."""

import os
import subprocess
import sys

import pytest

from ponymitsuba import backend
from ponymitsuba.errors import BackendError


@pytest.mark.parametrize(
    "path, major",
    [
        ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", 19),
        ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", 19),
        ("/usr/lib/llvm-18/lib/libLLVM.so", 18),
        ("/usr/lib/libLLVM-17.0.6.so", 17),
        ("/opt/homebrew/opt/llvm/lib/libLLVM.19.dylib", 19),
        ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", 15),
        ("/usr/lib/libfoo.so", None),
    ],
)
def test_llvm_version_from_file_name(path, major):
    assert backend.llvm_major_version(path) == major


def test_discovery_finds_a_new_enough_libllvm():
    path = backend.find_libllvm()
    assert path is not None, "setup installs libllvm19; discovery must find it"
    assert backend.llvm_major_version(path) >= backend.MIN_LLVM_MAJOR


def test_user_path_to_old_llvm_is_refused(monkeypatch, tmp_path):
    fake = tmp_path / "libLLVM-15.so.1"
    fake.write_bytes(b"")
    monkeypatch.setenv(backend.LLVM_ENV, str(fake))
    with pytest.raises(BackendError, match="libLLVM 15.*apt-get install libllvm19"):
        backend.ensure_libllvm()


def test_missing_user_path_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv(backend.LLVM_ENV, str(tmp_path / "nope.so"))
    with pytest.raises(BackendError, match="does not exist"):
        backend.ensure_libllvm()


def test_no_libllvm_gives_one_clear_message(monkeypatch):
    monkeypatch.delenv(backend.LLVM_ENV, raising=False)
    monkeypatch.setattr(backend, "find_libllvm", lambda min_major=16: None)
    with pytest.raises(BackendError, match="no libLLVM >= 16 found.*install"):
        backend.ensure_libllvm()


def test_unknown_variant_is_refused(monkeypatch):
    with pytest.raises(BackendError, match="unsupported"):
        backend.set_variant("scalar_spectral")
    monkeypatch.setenv(backend.VARIANT_ENV, "bogus")
    monkeypatch.setattr(backend, "_requested_variant", None)
    with pytest.raises(BackendError, match="PONYMITSUBA_VARIANT"):
        backend.chosen_variant()


def test_import_sets_llvm_path_and_renders_in_fresh_process():
    """A fresh interpreter without DRJIT_LIBLLVM_PATH gets one set and can run the LLVM backend."""
    env = {k: v for k, v in os.environ.items() if k not in (backend.LLVM_ENV, backend.VARIANT_ENV)}
    code = (
        "import os; from ponymitsuba.backend import mitsuba; mi = mitsuba();"
        "import drjit as dr; x = dr.sum(mi.Float([1.0, 2.0, 3.5]));"
        "print(mi.variant(), os.environ['DRJIT_LIBLLVM_PATH'], float(x[0]) if hasattr(x, '__len__') else float(x))"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    variant, path, total = out.stdout.split()
    assert variant == "llvm_ad_rgb"
    assert backend.llvm_major_version(path) >= 16
    assert float(total) == 6.5


def test_kernel_threads_sets_the_pool_inside_the_block_and_restores_it_after_an_error():
    import drjit as dr

    from ponymitsuba.backend import kernel_threads

    before = dr.thread_count()
    with pytest.raises(ZeroDivisionError), kernel_threads(1):
        assert dr.thread_count() == 1
        1 / 0
    assert dr.thread_count() == before
    with kernel_threads(None):
        assert dr.thread_count() == before
    with pytest.raises(BackendError, match="count must be >= 1"), kernel_threads(0):
        pass
