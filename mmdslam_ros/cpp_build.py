"""One g++ build at first use for the package's C++ kernels (rasteriser, tracker).

The kernels are plain C ABIs loaded with ctypes, so no Python headers are needed. A build
is cached under `$MMDSLAM_CACHE_DIR` (else `$XDG_CACHE_HOME`, else `~/.cache`) in a folder
keyed by the sources, the flags and the CPU: -march=native code must never load on a CPU
lacking its instructions (virtual CPUs often share one model name, so the instruction-set
flags are part of the key). Callers keep a pure numpy / torch reference for when no
compiler is present or the build fails.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path


def cpu_key() -> str:
    """Return the CPU's model name and instruction-set flags (the build's CPU key)."""
    found = {}
    try:
        lines = Path('/proc/cpuinfo').read_text(errors='replace').splitlines()
    except OSError:
        lines = []
    for line in lines:
        key = line.split(':', 1)[0].strip()
        if key in ('model name', 'flags', 'Features') and key not in found:
            found[key] = line
    return '\n'.join(found.values()) or platform.processor() + platform.machine()


def cache_root() -> Path:
    """Return the folder the package's builds are cached under."""
    root = os.environ.get('MMDSLAM_CACHE_DIR') or os.environ.get('XDG_CACHE_HOME')
    return (Path(root) if root else Path.home() / '.cache') / 'mmdslam_ros'


def build(name: str, sources: tuple, flags: tuple, headers: tuple = ()) -> Path:
    """Compile `sources` into `<cache>/<name>/<key>/<name>.so` unless cached; return it.

    Args:
        name: the library's name (its cache folder and file name).
        sources: the .cpp files compiled and linked together.
        flags: compiler flags (part of the key).
        headers: files the sources include (part of the key, not compiled).

    Raises:
        RuntimeError: no compiler on PATH, one that cannot run, or the compiler failed
            (its last error lines).
    """
    src = b''.join(Path(p).read_bytes() for p in tuple(sources) + tuple(headers))
    key = hashlib.sha256(src + ' '.join(flags).encode() + cpu_key().encode()).hexdigest()
    lib = cache_root() / name / key[:16] / f'{name}.so'
    if lib.exists():
        return lib
    cxx = os.environ.get('CXX') or shutil.which('g++') or shutil.which('c++')
    if cxx is None:
        raise RuntimeError('no C++ compiler (g++) on PATH')
    lib.parent.mkdir(parents=True, exist_ok=True)
    # Build to a temporary name and rename: a concurrent first use never sees half a file.
    fd, tmp = tempfile.mkstemp(suffix='.so', dir=lib.parent)
    os.close(fd)
    try:
        try:
            res = subprocess.run([cxx, *flags, *map(str, sources), '-o', tmp],
                                 capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:   # CXX names no program
            raise RuntimeError(f'cannot run the compiler {cxx}: {exc}') from exc
        if res.returncode != 0:
            raise RuntimeError(f'{cxx} failed: {res.stderr.strip()[-2000:]}')
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def load(name: str, sources: tuple, flags: tuple, switch: str, what: str, fallback: str,
         status: dict, headers: tuple = ()) -> ctypes.CDLL | None:
    """Build (`build`) and load a kernel library; None where it cannot be used.

    Args:
        switch: environment variable that switches the kernels off when '0'.
        what / fallback: names of the kernels and of the code that runs without them, for
            the one RuntimeWarning a failed build gives.
        status: its 'why' becomes the reason there is no library ('' when loaded).
    """
    if os.environ.get(switch, '1') == '0':
        status['why'] = f'switched off by {switch}=0'
        return None
    try:
        lib = ctypes.CDLL(str(build(name, sources, flags, headers)))
    except Exception as exc:  # compiler missing, build error, unloadable library
        status['why'] = f'building the {what} failed: {exc}'
        warnings.warn(f'{what} unavailable, using {fallback}: {status["why"]}',
                      RuntimeWarning, stacklevel=4)
        return None
    status['why'] = ''
    return lib
