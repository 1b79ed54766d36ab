"""Compile CasADi functions to C once and cache the shared library on disk.

The library is keyed by a hash of the generated C source, the compiler command and the CasADi version,
so a changed problem (horizon, robot description, cost structure) gets a new library and an unchanged one
is loaded in milliseconds. Without a working C compiler the caller keeps the in-memory functions.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

COMPILE_TIMEOUT_S = 300.0
"""A generous bound for one compilation; the NMPC library takes a few seconds."""
COMPILER_FLAGS = ("-O2", "-shared", "-fPIC")


def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/ductedfan-arm/nmpc`, or `~/.cache/ductedfan-arm/nmpc`."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ductedfan-arm" / "nmpc"


def find_compiler() -> str | None:
    """The C compiler to use: `$CC`, else `cc` or `gcc` on the PATH."""
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return candidate
    return None


@dataclass(frozen=True)
class CompiledLibrary:
    path: Path
    """The shared library."""
    functions: dict[str, ca.Function]
    """The compiled functions by name, loaded with `casadi.external`."""
    built_now: bool
    """True if this call compiled it, False if it came from the cache."""


class CodegenUnavailableError(RuntimeError):
    """No compiler, or compiling failed: the caller falls back to the in-memory functions."""


def compile_functions(functions: list[ca.Function], cache_dir: Path | None = None) -> CompiledLibrary:
    """Generate one C file for `functions`, compile it (unless cached) and load every function from it."""
    compiler = find_compiler()
    if compiler is None:
        raise CodegenUnavailableError("no C compiler found (set CC or install cc/gcc)")
    source = _generate_source(functions)
    command = (compiler, *COMPILER_FLAGS)
    key = hashlib.sha256("\n".join([ca.CasadiMeta.version(), " ".join(command), source]).encode()).hexdigest()[:20]
    directory = cache_dir or default_cache_dir()
    library = directory / f"nmpc_{key}.so"
    built_now = False
    if not library.exists():
        _compile(source, command, library)
        built_now = True
    loaded = {f.name(): ca.external(f.name(), str(library)) for f in functions}
    return CompiledLibrary(path=library, functions=loaded, built_now=built_now)


def _generate_source(functions: list[ca.Function]) -> str:
    generator = ca.CodeGenerator("nmpc_generated.c", {"with_header": False})
    for function in functions:
        generator.add(function)
    return str(generator.dump())


def _compile(source: str, command: tuple[str, ...], library: Path) -> None:
    """Compile into a temporary file next to the target, then rename: concurrent builders never see a
    half-written library."""
    try:
        library.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CodegenUnavailableError(f"cannot create the cache folder {library.parent}: {exc}") from None
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        c_file = Path(tmp) / "nmpc_generated.c"
        c_file.write_text(source, encoding="utf-8")
        tmp_library = Path(tmp) / library.name
        try:
            result = subprocess.run(
                [*command, str(c_file), "-o", str(tmp_library), "-lm"],
                capture_output=True,
                text=True,
                timeout=COMPILE_TIMEOUT_S,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CodegenUnavailableError(f"compiling the NMPC failed: {exc}") from None
        if result.returncode != 0:
            raise CodegenUnavailableError(f"compiling the NMPC failed: {result.stderr.strip()[-2000:]}")
        with contextlib.suppress(FileExistsError):
            os.replace(tmp_library, library)
