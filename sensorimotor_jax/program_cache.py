"""Traced programs kept on disk, so a new process skips tracing and lowering.

JAX's persistent compilation cache skips XLA compilation, but every process still traces
and lowers each program first: about 3.6 s per paper-scale run, half of it K-means. A
:func:`stage` is ``jax.jit`` plus, once :func:`enable` has named a directory, a
``jax.export`` copy of each traced program in that directory; a later process with the
same program deserialises it instead of tracing it again. ``stage.prepare`` compiles (or
loads) a program ahead of its call, e.g. on a thread while the host does other work: XLA
releases the GIL while it compiles or deserialises an executable.

A program is found again only under the same key: the stage's name, the library's source
(every ``.py`` file of the package), the JAX version and backend, the JAX flags that change
tracing, the static arguments and the shapes, dtypes and tree structure of the others.
Anything else (a static argument without a stable description, a call under a trace, a
sharded mesh) goes through plain ``jax.jit``. A file that cannot be read is deleted and the
program traced again. The outputs are those of ``jax.jit`` of the same function.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import logging
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax

log = logging.getLogger(__name__)

__all__ = ["enable", "directory", "stage", "stats"]

_DIR: Path | None = None
_STATS = {"hits": 0, "misses": 0, "bypassed": 0, "errors": 0, "prepared": 0}
_SUFFIX = ".jaxexport"
# Flags that change what a function traces to.
_FLAGS = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_default_matmul_precision", "jax_default_prng_impl",
          "jax_numpy_dtype_promotion", "jax_threefry_partitionable")


MAX_BYTES = 256 << 20  # default bound on the directory; least recently used programs go first


def enable(path: str | os.PathLike | None, *, max_bytes: int = MAX_BYTES) -> None:
    """Keep traced programs in ``path`` (created if needed); None turns the cache off.

    Programs are files named by their key; reading one marks it used. When the directory
    holds more than ``max_bytes`` of them, the least recently used are deleted first.
    """
    global _DIR
    if path is None:
        _DIR = None
        return
    try:
        import flatbuffers  # noqa: F401  (jax.export's serialisation needs it)
    except ImportError:
        log.warning("program cache off: jax.export serialisation needs the flatbuffers package")
        _DIR = None
        return
    _register_pytrees()
    try:
        Path(path).expanduser().mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("program cache off: cannot create %s (%s)", path, e)
        _DIR = None
        return
    _DIR = Path(path).expanduser()
    _prune(_DIR, max_bytes)


def _prune(directory: Path, max_bytes: int) -> None:
    """Delete the least recently used programs until the directory holds at most ``max_bytes``."""
    files = []
    for p in directory.glob(f"*{_SUFFIX}"):
        try:
            st = p.stat()
        except OSError:  # deleted meanwhile by another process
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in files)
    for _, size, p in sorted(files, key=lambda f: f[0]):
        if total <= max_bytes:
            break
        p.unlink(missing_ok=True)
        total -= size


def directory() -> Path | None:
    """The cache directory, or None when the cache is off."""
    return _DIR


def stats() -> dict[str, int]:
    """Counts of calls served from disk (hits), traced and saved (misses), bypassed, errors, and
    programs compiled ahead of their call by ``prepare`` (prepared)."""
    return dict(_STATS)


def stage(fun: Callable, *, static_argnames: Sequence[str] = (), name: str | None = None) -> Callable:
    """``jax.jit(fun, static_argnames=...)``, reusing traced programs across processes when enabled.

    Static arguments must be passed by keyword. The returned callable also has
    ``prepare(*args, **kwargs)``: the same arguments as a call, where any array may be a
    ``jax.ShapeDtypeStruct``; it loads (or traces) and compiles that program and keeps it,
    so that the matching call only runs it. A call that arrives while its program is being
    prepared (on another thread) waits for it instead of compiling it twice.

    Args:
      fun: the function (may already be jitted).
      static_argnames: its static arguments.
      name: part of the key (default: ``fun``'s module and qualified name).

    Returns:
      A callable with ``fun``'s signature.
    """
    static = tuple(static_argnames)
    jitted = jax.jit(fun, static_argnames=static)
    label = name or f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__qualname__', repr(fun))}"
    programs: dict[str, Future] = {}  # key -> Future of the program (jitted or compiled)
    lock = threading.Lock()

    def program(key, args, kwargs, statics, compile_now):
        while True:
            with lock:
                future, owner = programs.get(key), False
                if future is None:
                    future, owner = Future(), True
                    programs[key] = future
            if not owner:
                try:
                    return future.result()
                except Exception:  # the thread that owned it failed: build it here instead
                    continue
            try:
                if _DIR is None:
                    prog = jitted.lower(*args, **kwargs, **statics).compile()
                else:
                    prog = _load_or_export(key, jitted, args, kwargs, statics)
                    if compile_now:
                        prog = prog.lower(*args, **kwargs).compile()
            except BaseException as e:
                with lock:
                    programs.pop(key, None)
                future.set_exception(e)
                raise
            future.set_result(prog)
            return prog

    @functools.wraps(fun)
    def call(*args, **kwargs):
        if _DIR is None and not programs:
            return jitted(*args, **kwargs)
        statics = {k: kwargs.pop(k) for k in static if k in kwargs}
        key = _key(label, args, kwargs, statics)
        if key is None or (_DIR is None and key not in programs):
            _STATS["bypassed"] += _DIR is not None
            return jitted(*args, **kwargs, **statics)
        return program(key, args, kwargs, statics, compile_now=False)(*args, **kwargs)

    def prepare(*args, **kwargs) -> None:
        statics = {k: kwargs.pop(k) for k in static if k in kwargs}
        key = _key(label, args, kwargs, statics)
        if key is None:
            return
        program(key, args, kwargs, statics, compile_now=True)
        _STATS["prepared"] += 1

    call.prepare = prepare
    return call


def _load_or_export(key: str, jitted, args, kwargs, statics) -> Callable:
    path = _DIR / f"{key}{_SUFFIX}"
    if path.exists():
        try:
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
            _STATS["hits"] += 1
            try:
                os.utime(path)  # used now: pruned last
            except OSError:
                pass
            return jax.jit(exported.call)
        except Exception as e:  # a truncated or foreign file: trace again
            _STATS["errors"] += 1
            log.warning("program cache: could not read %s (%s); tracing again", path.name, e)
            path.unlink(missing_ok=True)
    exported = jax.export.export(jitted)(*args, **kwargs, **statics)
    _STATS["misses"] += 1
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(exported.serialize())
        os.replace(tmp, path)
    except OSError as e:  # a full or read-only disk costs the next process a trace, nothing more
        log.warning("program cache: could not write %s (%s)", path.name, e)
        tmp.unlink(missing_ok=True)
    return jax.jit(exported.call)


def _key(label: str, args, kwargs, statics) -> str | None:
    leaves, tree = jax.tree.flatten((args, kwargs))
    avals = []
    for leaf in leaves:
        if isinstance(leaf, jax.core.Tracer) or (isinstance(leaf, jax.Array) and not _single_device(leaf)):
            return None
        if isinstance(leaf, jax.ShapeDtypeStruct):
            if leaf.sharding is not None:
                return None
            aval = jax.core.ShapedArray(leaf.shape, leaf.dtype, weak_type=leaf.weak_type)
        else:
            aval = jax.typeof(leaf) if hasattr(jax, "typeof") else jax.core.get_aval(leaf)
        avals.append(f"{aval.str_short()}:{getattr(aval, 'weak_type', False)}")
    described = {k: _describe(v) for k, v in sorted(statics.items())}
    if any(v is None for v in described.values()):
        return None
    parts = [label, _source_digest(), jax.__version__, jax.default_backend(), str(jax.devices()[0].device_kind),
             repr([(f, getattr(jax.config, f, None)) for f in _FLAGS]), repr(described), str(tree), repr(avals)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:40]


def _single_device(x: jax.Array) -> bool:
    try:
        return len(x.sharding.device_set) == 1
    except Exception:
        return False


def _describe(value: Any) -> str | None:
    """A description of a static argument that is the same in every process, or None."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return repr(value)
    if isinstance(value, (tuple, list)):
        parts = [_describe(v) for v in value]
        return None if any(p is None for p in parts) else f"{type(value).__name__}({', '.join(parts)})"
    if isinstance(value, functools.partial):
        inner = _describe(value.func)
        args = _describe(value.args)
        kw = _describe(tuple(sorted(value.keywords.items())))
        return None if None in (inner, args, kw) else f"partial({inner}, {args}, {kw})"
    if inspect.isfunction(value) and "<" not in value.__qualname__:  # not a lambda or a closure
        return f"{value.__module__}.{value.__qualname__}"
    if hasattr(value, "__dataclass_fields__") and type(value).__dataclass_params__.frozen:
        return f"{type(value).__module__}.{value!r}"
    return None


@functools.cache
def _source_digest() -> str:
    """sha256 of every ``.py`` file of the package (path and contents)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


@functools.cache
def _register_pytrees() -> None:
    """Make the library's NamedTuples (stage inputs and outputs) serialisable by ``jax.export``."""
    from sensorimotor_jax.exploration import Transitions
    from sensorimotor_jax.kmeans import KMeansState
    from sensorimotor_jax.search import SearchPolicy, SearchTrials
    from sensorimotor_jax.sensor import Readout, Sensor

    for cls in (Transitions, KMeansState, SearchPolicy, SearchTrials, Readout, Sensor):
        try:
            jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
        except ValueError:  # already registered (e.g. the module was reloaded)
            pass
