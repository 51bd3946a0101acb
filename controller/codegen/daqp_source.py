"""The C sources of DAQP (dual active-set QP solver, MIT licence) for the generated C MPC.

The generated DAQP path (templates/tsc_daqp.c) links DAQP's own C library, the same release
as the Python path's ``daqp`` wheel (``DAQP_VERSION``), so that both run the same solver. The
sources come from that release's source distribution on the package index, pinned by its
SHA-256; they are not kept in this repository. Where they are found, in order:

1. ``$TSC_DAQP_SRC``: a directory holding ``csrc/src``, ``csrc/include`` and ``LICENSE`` (an
   unpacked sdist), for machines without the index;
2. the cache, ``$XDG_CACHE_HOME/truck-hil/daqp-<version>`` (default ``~/.cache``);
3. fetched once into the cache with ``pip download daqp==<version> --no-binary :all:``
   (the archive's SHA-256 is checked before it is unpacked).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

DAQP_VERSION = "0.11.0"
SDIST_SHA256 = "2f27baf18d2acca14186498e651b34e0bed455627e777d3fd8ba655e7e40f920"
# The library's translation units (its setup.py's list without the Cython wrapper).
DAQP_SOURCES = ("api.c", "auxiliary.c", "avi.c", "bnb.c", "daqp.c", "daqp_prox.c",
                "eq_elim.c", "factorization.c", "hierarchical.c", "presolve.c", "utils.c")


class DaqpSourceError(RuntimeError):
    """The DAQP sources could not be found or fetched (the message says where it looked)."""


def _complete(root: Path) -> bool:
    src = root / "csrc" / "src"
    return (root / "LICENSE").is_file() and (root / "csrc" / "include" / "daqp.h").is_file() \
        and all((src / name).is_file() for name in DAQP_SOURCES)


def cache_dir() -> Path:
    """Where the unpacked sources are kept: $XDG_CACHE_HOME/truck-hil/daqp-<version>."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "truck-hil" / f"daqp-{DAQP_VERSION}"


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of the file at ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def unpack_sdist(archive: Path, dest: Path) -> Path:
    """Check ``archive``'s SHA-256 against the pin, then unpack its LICENSE and csrc/ into
    ``dest`` (DaqpSourceError on a mismatch or a member outside the release's directory)."""
    digest = sha256_of(archive)
    if digest != SDIST_SHA256:
        raise DaqpSourceError(f"{archive}: SHA-256 {digest} is not the pinned daqp "
                              f"{DAQP_VERSION} source archive ({SDIST_SHA256})")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="daqp-", dir=dest.parent))
    try:
        _extract(archive, tmp)
        if not _complete(tmp):
            raise DaqpSourceError(f"{archive}: no complete DAQP C library in it")
        if not dest.exists():  # else another process unpacked it meanwhile
            tmp.rename(dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _extract(archive: Path, into: Path) -> None:
    """LICENSE and csrc/ of the release's top directory into ``into`` (nothing else)."""
    top = f"daqp-{DAQP_VERSION}/"
    with tarfile.open(archive, "r:gz") as tar:
        for m in tar.getmembers():
            if not m.isfile() or not (m.name == top + "LICENSE"
                                      or m.name.startswith(top + "csrc/")):
                continue
            rel = Path(m.name[len(top):])
            if ".." in rel.parts:
                raise DaqpSourceError(f"{archive}: member {m.name!r} leaves the release")
            out = into / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            src = tar.extractfile(m)
            assert src is not None
            out.write_bytes(src.read())


def fetch(dest: Path) -> Path:
    """Download the pinned sdist with pip into a temporary directory and unpack it to ``dest``."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", f"daqp=={DAQP_VERSION}", "--no-deps",
               "--no-binary", ":all:", "--quiet", "-d", tmp]
        p = subprocess.run(cmd, capture_output=True, text=True)
        archive = Path(tmp) / f"daqp-{DAQP_VERSION}.tar.gz"
        if p.returncode != 0 or not archive.is_file():
            raise DaqpSourceError(
                f"could not fetch the DAQP {DAQP_VERSION} C sources ({' '.join(cmd)}: "
                f"{p.stderr.strip() or p.stdout.strip()}); set TSC_DAQP_SRC to an unpacked "
                f"daqp-{DAQP_VERSION} source archive")
        return unpack_sdist(archive, dest)


def daqp_source(fetch_missing: bool = True) -> Path:
    """The directory with DAQP's LICENSE and csrc/ (module docstring for where it looks).

    Args:
        fetch_missing: download into the cache when neither TSC_DAQP_SRC nor the cache has it.
    """
    env = os.environ.get("TSC_DAQP_SRC")
    if env:
        root = Path(env)
        if not _complete(root):
            raise DaqpSourceError(f"TSC_DAQP_SRC={env}: no csrc/src, csrc/include and LICENSE "
                                  f"of daqp {DAQP_VERSION} there")
        return root
    root = cache_dir()
    if _complete(root):
        return root
    if not fetch_missing:
        raise DaqpSourceError(f"the DAQP {DAQP_VERSION} C sources are not in {root}")
    return fetch(root)
