"""The attention's fused C kernels (``csrc/attention.c``): compiled on first use, loaded with ctypes.

The attention's scores, softmax and value product are three torch kernels (batched
products of small matrices and a softmax) with the attention weights passing through
memory between them; the C kernels do all three per block (a sample's Frame Attention,
a sample's head of the variants) while its scores stay in the core's cache, forward and
backward; the variants' kernel also forms its scores there, straight from the features
and products of the folded weights, and its values (BENCHMARKS.md, section 6). Two more
form the folds those kernels read (products of the weights, once per batch, a dozen small
torch ops each way otherwise), and one is Hard-Gated Attention's per-feature read-out, two
dot products per feature, which torch's batched products run far below their speed on
wider shapes. It is plain C with no torch headers, so compiling it
takes a second or two with the system's C compiler (``$CC``, else ``cc``), with
nothing of torch's to compile against; the shared library is kept in
``$FA_NATIVE_CACHE`` (default ``~/.cache/fa/native``) under a name that hashes the
source, the flags and the CPU, so it is built once per machine and rebuilt when any
of them changes. Several processes may build it at once: each writes its own file and
renames it into place.

Where there is no compiler, the build fails, or ``FA_NATIVE=0`` is set, :func:`kernels`
gives ``None`` and ``fa_cli.nets.frame_attention`` evaluates the same functions with torch ops (the
results agree to float32 rounding; tests/test_nets.py checks both against the plain
equations). :func:`describe` says which one this process uses; every attempt stores
it in its provenance.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from fa_cli.host import cpu_model

SOURCE = Path(__file__).resolve().parent.parent / "csrc" / "attention.c"
# Reassociation lets the compiler vectorize the sums; each flag is named on its own, not
# -ffast-math, which would also link code that flushes subnormals for the whole process.
FLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-fno-math-errno", "-fno-trapping-math",
         "-fassociative-math", "-fno-signed-zeros")
_P, _I = ctypes.c_void_p, ctypes.c_int


def _cpu_flags() -> str:
    """The CPU's feature flags (Linux), so a library built for one CPU is never loaded on another."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return ""


def _cache_dir() -> Path:
    if os.environ.get("FA_NATIVE_CACHE"):
        return Path(os.environ["FA_NATIVE_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fa" / "native"


def _build() -> tuple[ctypes.CDLL | None, str]:
    """The loaded library and how it came, or None and why not."""
    compiler = os.environ.get("CC") or "cc"
    if shutil.which(compiler) is None:
        return None, f"torch ops (no C compiler: {compiler} not found)"
    try:
        source = SOURCE.read_bytes()
    except OSError as exc:
        return None, f"torch ops (no kernel source: {exc})"
    key = hashlib.sha256(b"\0".join([source, " ".join(FLAGS).encode(), compiler.encode(),
                                     cpu_model().encode(), _cpu_flags().encode(), sys.platform.encode()]))
    library = _cache_dir() / f"attention-{key.hexdigest()[:16]}.so"
    if not library.exists():
        try:
            library.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=library.parent) as scratch:
                built = Path(scratch) / library.name
                subprocess.run([compiler, *FLAGS, "-o", str(built), str(SOURCE)], check=True, capture_output=True,
                               text=True, timeout=120)
                os.replace(built, library)
        except (OSError, subprocess.SubprocessError) as exc:
            errors = [line for line in (getattr(exc, "stderr", None) or "").splitlines() if "error" in line]
            return None, f"torch ops (building {SOURCE.name} failed: {errors[0] if errors else exc})"
    try:
        lib = ctypes.CDLL(str(library))
    except OSError as exc:
        return None, f"torch ops (loading {library} failed: {exc})"
    lib.fa_core.argtypes = [_I, _I, _I, _I, _I, ctypes.c_float, *[_P] * 8]
    lib.fa_core_backward.argtypes = [_I, _I, _I, _I, _I, ctypes.c_float, *[_P] * 12]
    lib.variant_attend.argtypes = [_I, _I, _I, _I, _P, _I, _P, _P, _P, _P]
    lib.variant_attend_backward.argtypes = [_I, _I, _I, _I, _P, _I, _P, _P, _P, _P, _P, _P, _P]
    lib.feature_core.argtypes = [_I, _I, _I, _I, _P, _I, *[_P] * 6]
    lib.feature_core_backward.argtypes = [_I, _I, _I, _I, _P, _I, *[_P] * 11]
    for function in (lib.fa_core, lib.fa_core_backward, lib.variant_attend, lib.variant_attend_backward,
                     lib.feature_core, lib.feature_core_backward):
        function.restype = _I
    lib.fa_fold.argtypes = [_I, _I, _I, *[_P] * 8]
    lib.fa_fold_backward.argtypes = [_I, _I, _I, *[_P] * 12]
    lib.fa_fold.restype = lib.fa_fold_backward.restype = _I
    lib.variant_fold.argtypes = [_I, _I, _I, ctypes.c_float, *[_P] * 6]
    lib.variant_fold_backward.argtypes = [_I, _I, _I, ctypes.c_float, *[_P] * 9]
    lib.variant_fold.restype = lib.variant_fold_backward.restype = _I
    lib.feature_readout.argtypes = [_I, _I, _I, _I, _P, _P, _P, _P]
    lib.feature_readout_backward.argtypes = [_I, _I, _I, _I, _P, _P, _P, _P, _P, _P]
    lib.feature_readout.restype = lib.feature_readout_backward.restype = None
    return lib, f"C kernel {library.name} ({compiler})"


@functools.cache
def _loaded() -> tuple[ctypes.CDLL | None, str]:
    return _build()


def kernels() -> ctypes.CDLL | None:
    """The compiled kernels, or None: disabled (``FA_NATIVE=0``), no compiler, or the build failed."""
    if os.environ.get("FA_NATIVE") == "0":
        return None
    return _loaded()[0]


def describe() -> str:
    """What evaluates the extractors' attention in this process: the C kernel (its file), or torch ops and why."""
    if os.environ.get("FA_NATIVE") == "0":
        return "torch ops (FA_NATIVE=0)"
    return _loaded()[1]
