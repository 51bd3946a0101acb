"""Compile the generated library with gcc (strict C99) and report its memory use.

``build(out_dir)`` compiles tsc.c and tsc_data.c (and tsc_est.c, tsc_est_data.c when the
estimator was emitted) with ``-std=c99 -Wall -Wextra -Werror -O2 -fstack-usage -fPIC`` into
objects (for ``size`` and the .su stack files) and links them into ``libtsc.so`` for the ctypes
wrapper. ``memory_report`` reads the .su files (bytes of stack per
function; the entry points' worst path follows the static call graph parsed from tsc.c, which
has no recursion and no function pointers) and the section sizes.
"""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from controller.codegen.emitter import DAQP_CFLAGS, DAQP_DIR, EST_SOURCES, SOURCES

CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-fstack-usage")
LIB_NAME = "libtsc.so"

_FUNC_DEF = re.compile(r"^(?:static\s+)?(?:const\s+)?\w+\s+\**(\w+)\([^;]*?\)\s*\{", re.M | re.S)


def call_graph(source: str) -> dict[str, tuple[str, ...]]:
    """Static call graph of a C file whose function definitions start at column 0.

    That is the template's style; the template has no function pointers, so this graph is
    complete. Used for the worst-case stack and to prove there is no recursion.

    Args:
        source: the C source text.

    Returns:
        {function: its callees defined in ``source``, sorted}.
    """
    bodies: dict[str, str] = {}
    for m in _FUNC_DEF.finditer(source):
        start = m.end() - 1
        depth = 0
        for i in range(start, len(source)):
            depth += source[i] == "{"
            depth -= source[i] == "}"
            if depth == 0:
                bodies[m.group(1)] = source[start:i + 1]
                break
    return {fn: tuple(sorted(g for g in bodies if re.search(rf"\b{g}\s*\(", body)))
            for fn, body in bodies.items()}


class BuildError(RuntimeError):
    """The compiler failed: carries its command line and output."""


@dataclass
class MemoryReport:
    """Bytes. stack: per function (from -fstack-usage); sections: text/data/bss per object."""

    stack: dict[str, int] = field(default_factory=dict)
    stack_kind: dict[str, str] = field(default_factory=dict)
    worst_stack: dict[str, int] = field(default_factory=dict)  # entry point -> deepest path
    sections: dict[str, dict[str, int]] = field(default_factory=dict)
    ctx_size: int = 0
    rodata: int = 0
    estimator: bool = False  # the library has the state estimator (tsc_est.c)
    est_ctx_size: int = 0
    est_rodata: int = 0
    # DAQP path: bytes its set-up took of the arena in tsc_ctx, and the largest stack frame of a
    # DAQP function (its call graph has recursion on branch-and-bound paths this QP never takes,
    # so the deepest DAQP path is not bounded statically; worst_stack covers our code only).
    daqp_arena_bytes: int = 0
    daqp_largest_frame: int = 0

    def as_dict(self) -> dict:
        """The report as a JSON-ready dict (estimator entries only with the estimator)."""
        d = {"stack_per_function": self.stack, "stack_kind": self.stack_kind,
             "worst_stack": self.worst_stack, "sections": self.sections,
             "ctx_size": self.ctx_size, "const_tables_rodata": self.rodata}
        if self.estimator:
            d.update(est_ctx_size=self.est_ctx_size, est_const_tables_rodata=self.est_rodata)
        if self.daqp_largest_frame:
            d.update(daqp_arena_bytes=self.daqp_arena_bytes,
                     daqp_largest_frame=self.daqp_largest_frame)
        return d

    def format(self) -> str:
        """The report as text, one figure (bytes) a line."""
        lines = ["memory (bytes):"]
        for name, n in self.worst_stack.items():
            lines.append(f"  worst-case stack from {name}(): {n}")
        for obj, sec in self.sections.items():
            lines.append(f"  {obj}: text {sec['text']}, data {sec['data']}, bss {sec['bss']}")
        lines.append(f"  const tables (.rodata of tsc_data.o): {self.rodata}")
        lines.append(f"  sizeof(tsc_ctx) (one controller instance, all working memory): "
                     f"{self.ctx_size}")
        if self.daqp_largest_frame:
            lines.append(f"  DAQP arena in tsc_ctx taken by its set-up: {self.daqp_arena_bytes}"
                         f"; largest DAQP stack frame: {self.daqp_largest_frame} (DAQP's own "
                         f"paths are not in the worst-case figures above)")
        if self.estimator:
            lines.append(f"  estimator const tables (.rodata of tsc_est_data.o): "
                         f"{self.est_rodata}")
            if self.est_ctx_size:  # 0: not loaded (a cross build): see the host figure
                lines.append(f"  sizeof(tsc_est_ctx) (one estimator instance, all working "
                             f"memory): {self.est_ctx_size}")
        return "\n".join(lines)


def compiler() -> str:
    """Path of gcc (else cc) on PATH; BuildError without one."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise BuildError("no C compiler (gcc) on PATH")
    return cc


def _run(cmd: list[str], cwd: Path) -> None:
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if p.returncode != 0:
        raise BuildError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout}{p.stderr}")


def sources(out_dir: str | Path) -> tuple[str, ...]:
    """The C sources emitted into ``out_dir``: the MPC's and, when emitted, the estimator's.

    Returns:
        File names relative to out_dir, e.g. ('tsc.c', 'tsc_data.c').
    """
    out = Path(out_dir)
    return tuple(s for s in (*SOURCES, *EST_SOURCES) if (out / s).exists())


def build(out_dir: str | Path) -> Path:
    """Compile objects and libtsc.so in ``out_dir`` (with the estimator when emitted there).

    Returns:
        The path of libtsc.so (BuildError if the compiler fails).
    """
    out = Path(out_dir)
    cc = compiler()
    srcs = sources(out)
    objs = [src[:-2] + ".o" for src in srcs]
    daqp = daqp_sources(out)
    extra = ("-I" + DAQP_DIR + "/include",) if daqp else ()
    for src, obj in zip(srcs, objs, strict=True):  # -fPIC: the same objects go in the .so
        _run([cc, *CFLAGS, *extra, "-fPIC", "-c", src, "-o", obj], out)
    for src in daqp:
        objs.append(daqp_object(src))
        _run([cc, *DAQP_CFLAGS, "-fPIC", "-c", src, "-o", objs[-1]], out)
    _run([cc, "-shared", *objs, "-o", LIB_NAME, "-lm"], out)
    return out / LIB_NAME


def daqp_sources(out_dir: str | Path) -> tuple[str, ...]:
    """DAQP's C sources in out_dir/daqp/src (the DAQP path), relative to out_dir; () without."""
    src = Path(out_dir) / DAQP_DIR / "src"
    return tuple(f"{DAQP_DIR}/src/{p.name}" for p in sorted(src.glob("*.c")))


def daqp_object(src: str) -> str:
    """The object of DAQP source ``src`` (daqp/src/api.c -> daqp_api.o), as in the Makefile."""
    return "daqp_" + Path(src).stem + ".o"


def cross_compile(out_dir: str | Path, cc: str, flags: tuple[str, ...] = ()) -> Path:
    """Compile the objects for a target with a cross compiler into out_dir/target/.

    memory_report(dir, size=<prefix>size) then gives the target's stack and section figures.

    Args:
        out_dir: the emitted library's directory.
        cc: the cross compiler, e.g. arm-none-eabi-gcc.
        flags: target flags, e.g. -mcpu=cortex-r5 -mfpu=vfpv3-d16 -mfloat-abi=hard.

    Returns:
        The target directory.
    """
    out = Path(out_dir)
    tgt = out / "target"
    tgt.mkdir(exist_ok=True)
    for name in ("tsc.c", "tsc.h", "tsc_config.h", "tsc_data.c", "tsc_data.h", "tsc_est.c",
                 "tsc_est.h", "tsc_est_config.h", "tsc_est_data.c", "tsc_est_data.h",
                 "tsc_daqp.c", "tsc_daqp.h", "tsc_daqp_arena.h"):
        if (out / name).exists():
            shutil.copyfile(out / name, tgt / name)
    daqp = daqp_sources(out)
    if daqp:
        shutil.rmtree(tgt / DAQP_DIR, ignore_errors=True)
        shutil.copytree(out / DAQP_DIR, tgt / DAQP_DIR)
    extra = ("-I" + DAQP_DIR + "/include",) if daqp else ()
    for src in sources(tgt):
        _run([cc, *CFLAGS, *extra, *flags, "-c", src, "-o", src[:-2] + ".o"], tgt)
    for src in daqp:
        _run([cc, *DAQP_CFLAGS, *flags, "-c", src, "-o", daqp_object(src)], tgt)
    return tgt


def worst_stack(fn: str, stack: dict[str, int], calls: dict[str, tuple[str, ...]],
                seen: tuple[str, ...] = ()) -> int:
    """Deepest stack (bytes) from ``fn``: own frame + the deepest callee path.

    Functions without a .su entry were inlined (their frame is inside the caller's).

    Args:
        stack: bytes of each function's own frame (the .su files).
        calls: the call graph (:func:`call_graph`).
        seen: the callers on the path so far (ValueError on recursion).
    """
    if fn in seen:
        raise ValueError(f"codegen: recursion {' -> '.join((*seen, fn))} in the call graph")
    own = stack.get(fn, 0)
    return own + max((worst_stack(c, stack, calls, (*seen, fn)) for c in calls.get(fn, ())),
                     default=0)


def memory_report(out_dir: str | Path, size: str | None = None) -> MemoryReport:
    """Stack (.su), sections and sizeof(tsc_ctx) of the library built in ``out_dir``.

    Args:
        out_dir: the build directory (sizeof read only when libtsc.so is there).
        size: the size tool run as ``size -A`` (default: size on PATH; none: no sections).
    """
    out = Path(out_dir)
    rep = MemoryReport()
    for su in sorted(out.glob("*.su")):
        for line in su.read_text().splitlines():
            m = re.match(r".*:\d+:\d+:(\w+)\s+(\d+)\s+(\w+)", line)
            if m:
                rep.stack[m.group(1)] = int(m.group(2))
                rep.stack_kind[m.group(1)] = m.group(3)
    rep.estimator = (out / "tsc_est.c").exists()
    entries = {"tsc.c": ("tsc_step", "tsc_solve", "tsc_solve_road"),
               "tsc_est.c": ("tsc_est_update",)}
    for src, names in entries.items():
        if (out / src).exists():
            calls = call_graph((out / src).read_text())
            for entry in names:
                rep.worst_stack[entry] = worst_stack(entry, rep.stack, calls)
    size = size or shutil.which("size")
    if size:
        for obj in (s[:-2] + ".o" for s in sources(out)):
            p = subprocess.run([size, "-A", str(out / obj)], capture_output=True, text=True)
            secs: dict[str, int] = {}
            for line in p.stdout.splitlines():
                parts = line.split()
                if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
                    secs[parts[0]] = secs.get(parts[0], 0) + int(parts[1])
            text = sum(v for k, v in secs.items() if k.startswith(".text"))
            data = sum(v for k, v in secs.items() if k.startswith(".data"))
            bss = sum(v for k, v in secs.items() if k.startswith(".bss"))
            rod = sum(v for k, v in secs.items() if k.startswith(".rodata"))
            rep.sections[obj] = {"text": text, "data": data, "bss": bss, "rodata": rod}
        rep.rodata = rep.sections.get("tsc_data.o", {}).get("rodata", 0)
        rep.est_rodata = rep.sections.get("tsc_est_data.o", {}).get("rodata", 0)
    daqp_fns = {fn for src in daqp_sources(out) for fn in
                call_graph((out / src).read_text())}
    rep.daqp_largest_frame = max((rep.stack.get(fn, 0) for fn in daqp_fns), default=0)
    lib = out / LIB_NAME
    if lib.exists():
        so = ctypes.CDLL(str(lib))
        if hasattr(so, "tsc_ctx_size"):
            so.tsc_ctx_size.restype = ctypes.c_uint32
            rep.ctx_size = int(so.tsc_ctx_size())
        if daqp_fns and hasattr(so, "tsc_daqp_arena_bytes"):
            ctx = ctypes.create_string_buffer(rep.ctx_size)
            so.tsc_init(ctx)
            so.tsc_daqp_arena_bytes.restype = ctypes.c_uint32
            rep.daqp_arena_bytes = int(so.tsc_daqp_arena_bytes(ctx))
        if rep.estimator:
            so.tsc_est_ctx_size.restype = ctypes.c_uint32
            rep.est_ctx_size = int(so.tsc_est_ctx_size())
    return rep
