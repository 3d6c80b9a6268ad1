"""Traced programs kept on disk, so a new process skips tracing and lowering.

The rule: every program of the library is compiled through :func:`stage` (a module-level
``stage(fun, ...)`` or ``@functools.partial(stage, ...)``), and no module but this one calls
``jax.jit`` (tests/test_import_graph.py checks it).

JAX's persistent compilation cache skips XLA compilation, but every process still traces
and lowers each program first: a large part of a run's start-up, K-means most of all. A
:func:`stage` is ``jax.jit`` plus, once :func:`enable` has named a directory, a
``jax.export`` copy of each traced program in that directory; a later process with the
same program deserialises it instead of tracing it again. ``stage.prepare`` compiles (or
loads) a program ahead of its call, e.g. on a thread while the host does other work: XLA
releases the GIL while it compiles or deserialises an executable.

A program is found again only under the same key: the stage's name and donated arguments, the
library's source (every ``.py`` file of the package), the JAX version and backend, the JAX flags
that change tracing, the static arguments and the shapes, dtypes and tree structure of the others.
Anything else (a static argument without a stable description, a call under a trace, a
sharded mesh) goes through plain ``jax.jit``. The outputs are those of ``jax.jit`` of the same
function. ``jax.export`` keeps no buffer donation, so a program read from disk is jitted with
the stage's donated arguments.

A static argument is part of the key only through a description of everything its program can
depend on; without one, the call is not cached (plain ``jax.jit``, counted as ``bypassed``):

- ``None``, ``bool``, ``int``, ``float``, ``str``, and tuples, lists and str-keyed dicts of them;
- NumPy arrays and scalars (and single-device ``jax.Array`` values): their dtype, shape and the
  sha256 of their bytes, so one changed pixel of an image gives another key;
- a function of this package, found under its module and qualified name (no lambda, closure or
  wrapper): its code is the package's source, already in the key;
- a frozen dataclass of this package whose fields are all describable (e.g. ``NoiseField``);
- a ``functools.partial`` of a describable callable with describable arguments.

A callable from outside the package (a user's environment generator, say) is never described:
it may read a file, a global or a closure when it is traced, and no digest of its module's source
would see that data. Its programs run under plain ``jax.jit``. The staged function itself is the
caller's: one from outside the package is keyed by the sha256 of its source file (or of its code
object when it has no file), and it must read no outside state when traced.

Each file is a header (magic, format version, payload length, sha256) followed by the names of
the NamedTuple types in the program's inputs and outputs and the ``jax.export`` payload. A file
whose header or checksum does not match, that cannot be deserialised, or whose program fails on
its first call (lowering or compiling it) is deleted and the program traced again; a program that
cannot be exported or serialised runs under plain ``jax.jit``. Each costs one warning per process
(later ones are logged at debug level). NamedTuples are registered for serialisation as they are
met, under ``module.qualname``, so the cache needs to know none of the types it carries.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import logging
import marshal
import os
import struct
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax
import numpy as np

log = logging.getLogger(__name__)

__all__ = ["enable", "directory", "describe", "stage", "stats"]

_DIR: Path | None = None
_STATS = {"hits": 0, "misses": 0, "bypassed": 0, "errors": 0, "prepared": 0}
_SUFFIX = ".jaxexport"
_MAGIC = b"SMJXPROG"
_FORMAT = 1
# magic, format, payload length, sha256 of (type names + payload), length of the type names
_HEADER = struct.Struct("<8sIQ32sI")
_TYPES: dict[str, type] = {}  # serialised name -> NamedTuple registered by this module
_WARNED = False  # one warning per process; later problems go to the debug log
# Flags that change what a function traces to.
_FLAGS = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_default_matmul_precision", "jax_default_prng_impl",
          "jax_numpy_dtype_promotion", "jax_threefry_partitionable")
_PACKAGE = __name__.rpartition(".")[0]  # the library whose source is in every key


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


def stage(
    fun: Callable,
    *,
    static_argnames: str | Sequence[str] = (),
    donate_argnames: str | Sequence[str] = (),
    name: str | None = None,
) -> Callable:
    """``jax.jit(fun, static_argnames=..., donate_argnames=...)``, reusing traced programs across
    processes when enabled. The one place the library jits: ``fun`` is a plain function.

    Static and donated arguments may be passed by position or keyword. A donated argument's
    buffers are given to the program on every path (plain jit, a program read from disk or
    compiled by ``prepare``): the caller's array is deleted, and its memory may hold the output.
    The returned callable also has ``prepare(*args, **kwargs)``: the same arguments as a call,
    where any array may be a ``jax.ShapeDtypeStruct``; it loads (or traces) and compiles that
    program and keeps it, so that the matching call only runs it. A call that arrives while its
    program is being prepared (on another thread) waits for it instead of compiling it twice.
    ``lower`` and ``_cache_size`` are ``jax.jit``'s, ``clear_cache`` drops every program it holds
    (``jax.jit``'s and those loaded or prepared), and ``__wrapped__`` is ``fun``.

    Args:
      fun: a plain function; a callable from ``stage`` is staged again from its plain function.
      static_argnames: its static arguments.
      donate_argnames: its arguments whose buffers the program may reuse (consumed).
      name: part of the key (default: ``fun``'s module and qualified name).

    Returns:
      A callable with ``fun``'s signature.

    Raises:
      ValueError: ``fun`` is already jitted, or an argument is both static and donated.
    """
    fun = getattr(fun, "_stage_plain", fun)
    if isinstance(fun, jax.stages.Wrapped):
        raise ValueError(f"stage({getattr(fun, '__name__', fun)}): the function is already jitted; pass the plain "
                         "function and give its static and donated arguments to stage.")
    static, donate = _names(static_argnames), _names(donate_argnames)
    if set(static) & set(donate):
        raise ValueError(f"stage: {sorted(set(static) & set(donate))} cannot be both static and donated.")
    jitted = jax.jit(fun, static_argnames=static, donate_argnames=donate)
    label = name or f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__qualname__', repr(fun))}"
    label += f"\ndonated {donate!r}"
    code = _code_digest(fun)
    label = None if code is None else f"{label}\ncode {code}"
    positional, n_only = _positional_names(fun)
    # Arguments from the first positional static on are passed by keyword, so the key sees the statics.
    moved = max(n_only, min((positional.index(k) for k in static if k in positional), default=len(positional)))
    programs: dict[str, Future] = {}  # key -> Future of the program (jitted or compiled)
    lock = threading.Lock()

    def key_of(args, kwargs, statics) -> str | None:
        return None if label is None else _key(label, args, kwargs, statics)

    def split(args, kwargs):
        """(args, kwargs, statics): positional statics and the arguments after them by keyword."""
        if moved < len(args) <= len(positional):
            kwargs = {**dict(zip(positional[moved:], args[moved:])), **kwargs}
            args = args[:moved]
        statics = {k: kwargs.pop(k) for k in static if k in kwargs}
        return args, kwargs, statics

    def donation(args, kwargs):
        """(argnums, argnames) donated in a call with these dynamic arguments."""
        nums = tuple(i for i, k in enumerate(positional[:len(args)]) if k in donate)
        return nums, tuple(k for k in kwargs if k in donate)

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
                    prog = _cached_program(_DIR / f"{key}{_SUFFIX}", jitted, args, kwargs, statics, compile_now,
                                           donation(args, kwargs))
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
        args, kwargs, statics = split(args, kwargs)
        key = key_of(args, kwargs, statics)
        if key is None or (_DIR is None and key not in programs):
            _STATS["bypassed"] += _DIR is not None
            return jitted(*args, **kwargs, **statics)
        return program(key, args, kwargs, statics, compile_now=False)(*args, **kwargs)

    def prepare(*args, **kwargs) -> None:
        args, kwargs, statics = split(args, kwargs)
        key = key_of(args, kwargs, statics)
        if key is None:
            return
        program(key, args, kwargs, statics, compile_now=True)
        _STATS["prepared"] += 1

    def clear_cache() -> None:
        jitted.clear_cache()
        with lock:
            programs.clear()

    call.prepare = prepare
    call.lower = jitted.lower
    call._cache_size = jitted._cache_size
    call.clear_cache = clear_cache
    call._stage_plain = fun
    return call


def _names(names: str | Sequence[str]) -> tuple[str, ...]:
    return (names,) if isinstance(names, str) else tuple(names)


def _positional_names(fun: Callable) -> tuple[list[str], int]:
    """The names of ``fun``'s parameters that can be passed by position, and how many of them
    (from the front) cannot be passed by keyword."""
    try:
        params = inspect.signature(fun).parameters.values()
    except (TypeError, ValueError):
        return [], 0
    kinds = [p.kind for p in params]
    names = [p.name for p in params]
    n = next((i for i, k in enumerate(kinds) if k not in (inspect.Parameter.POSITIONAL_ONLY,
                                                           inspect.Parameter.POSITIONAL_OR_KEYWORD)), len(kinds))
    return names[:n], sum(k is inspect.Parameter.POSITIONAL_ONLY for k in kinds[:n])


def _cached_program(path: Path, jitted, args, kwargs, statics, compile_now: bool,
                    donated: tuple[tuple[int, ...], tuple[str, ...]]) -> Callable:
    """The program for these arguments: read from ``path``, else traced and saved there.

    ``donated`` (argnums, argnames) are given to the program's ``jax.jit``: ``jax.export``
    keeps no donation of its own.

    Any failure to read, export, serialise, lower or compile the cached copy ends in ``jitted``
    (with the static arguments bound); a failing copy is deleted. With ``compile_now`` the
    result is compiled; otherwise its first call is checked the same way.
    """
    fallback = functools.partial(jitted, **statics)
    exported = _read(path)
    if exported is None:
        exported = _export(path, jitted, args, kwargs, statics)
    if exported is None:
        return jitted.lower(*args, **kwargs, **statics).compile() if compile_now else fallback
    loaded = jax.jit(exported.call, donate_argnums=donated[0], donate_argnames=donated[1])
    if not compile_now:
        return _FirstCallChecked(loaded, fallback, path)
    try:
        return loaded.lower(*args, **kwargs).compile()
    except Exception as e:
        _drop(path, "could not compile", e)
        return jitted.lower(*args, **kwargs, **statics).compile()


class _FirstCallChecked:
    """A program from disk whose first call lowers and compiles it: if that fails, the file is
    deleted and this call and the later ones go to ``fallback`` (plain jit)."""

    def __init__(self, loaded: Callable, fallback: Callable, path: Path):
        self._fun, self._fallback, self._path, self._checked = loaded, fallback, path, False

    def __call__(self, *args, **kwargs):
        if self._checked:
            return self._fun(*args, **kwargs)
        try:
            out = self._fun(*args, **kwargs)
        except Exception as e:
            _drop(self._path, "could not run", e)
            self._fun = self._fallback
            out = self._fun(*args, **kwargs)  # an error of the function itself is raised here
        self._checked = True
        return out


def _read(path: Path) -> jax.export.Exported | None:
    """The program saved in ``path``; None if there is none, or it is damaged (then deleted)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        _drop(path, "could not read", e)
        return None
    try:
        names, payload = _unpack(data)
        if any(_resolve(n) is None for n in names):  # a type whose module is not imported: trace again
            log.debug("program cache: %s needs types not loaded here (%s)", path.name, names)
            return None
        exported = jax.export.deserialize(bytearray(payload))
    except Exception as e:
        _drop(path, "could not read", e)
        return None
    _STATS["hits"] += 1
    try:
        os.utime(path)  # used now: pruned last
    except OSError:
        pass
    return exported


def _export(path: Path, jitted, args, kwargs, statics) -> jax.export.Exported | None:
    """Trace ``jitted`` with ``jax.export`` and save it in ``path``; None if it cannot be exported
    or serialised (a file that cannot be written costs only the next process a trace)."""
    try:
        exported = jax.export.export(jitted)(*args, **kwargs, **statics)
        _STATS["misses"] += 1
        names = [_register(t) for t in _namedtuple_types(exported.in_tree, exported.out_tree)]
        data = _pack(names, exported.serialize())
    except Exception as e:
        _STATS["errors"] += 1
        _warn("program cache: could not export %s (%s: %.300s); using jax.jit", path.name, type(e).__name__, e)
        return None
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as e:
        _STATS["errors"] += 1
        _warn("program cache: could not write %s (%s)", path.name, e)
        tmp.unlink(missing_ok=True)
    return exported


def _drop(path: Path, what: str, e: Exception) -> None:
    _STATS["errors"] += 1
    _warn("program cache: %s %s (%s: %.300s); deleted it, tracing again", what, path.name, type(e).__name__, e)
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def _warn(msg: str, *args) -> None:
    global _WARNED
    if _WARNED:
        log.debug(msg, *args)
        return
    _WARNED = True
    log.warning(msg + "; later problems of the program cache are logged at debug level", *args)


def _pack(names: Sequence[str], payload: bytes) -> bytes:
    """Header + type names + payload, as written to a file."""
    body = "\n".join(names).encode()
    digest = hashlib.sha256(body)
    digest.update(payload)
    return _HEADER.pack(_MAGIC, _FORMAT, len(payload), digest.digest(), len(body)) + body + payload


def _unpack(data: bytes) -> tuple[list[str], memoryview]:
    """The type names and payload of a file's contents; ValueError if it is not one :func:`_pack` wrote."""
    if len(data) < _HEADER.size:
        raise ValueError(f"{len(data)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, n_payload, digest, n_body = _HEADER.unpack_from(data)
    if magic != _MAGIC or version != _FORMAT:
        raise ValueError(f"not a program-cache file of format {_FORMAT} (magic {magic!r}, format {version})")
    if _HEADER.size + n_body + n_payload != len(data):
        raise ValueError(f"{len(data)} bytes, the header says {_HEADER.size + n_body + n_payload}")
    view = memoryview(data)
    if hashlib.sha256(view[_HEADER.size:]).digest() != digest:
        raise ValueError("checksum mismatch")
    body = bytes(view[_HEADER.size:_HEADER.size + n_body]).decode()
    return (body.split("\n") if body else []), view[_HEADER.size + n_body:]


def _is_namedtuple(cls) -> bool:
    return isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields") and hasattr(cls, "_make")


def _namedtuple_types(*trees: jax.tree_util.PyTreeDef) -> list[type]:
    """The NamedTuple classes among the nodes of these tree structures, each once, in order met."""
    found: dict[type, None] = {}
    stack = list(reversed(trees))
    while stack:
        tree = stack.pop()
        node = tree.node_data()
        if node is not None and _is_namedtuple(node[0]):
            found.setdefault(node[0])
        stack.extend(reversed(tree.children()))
    return list(found)


def _register(cls: type) -> str:
    """Register a NamedTuple for ``jax.export`` serialisation (once); its name in the file."""
    name = f"{cls.__module__}:{cls.__qualname__}"
    if _TYPES.get(name) is not cls:
        try:
            jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
        except ValueError:  # registered already, here or by its own module; a clash fails in serialize
            pass
        _TYPES[name] = cls
    return name


def _resolve(name: str) -> type | None:
    """The NamedTuple named ``module:qualname``, registered; None if its module is not imported."""
    cls = _TYPES.get(name)
    if cls is None:
        module, _, qualname = name.partition(":")
        cls = sys.modules.get(module)
        for part in qualname.split("."):
            cls = getattr(cls, part, None)
        if not _is_namedtuple(cls):
            return None
        _register(cls)
    return cls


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
    described = {k: describe(v) for k, v in sorted(statics.items())}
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


def describe(value: Any) -> str | None:
    """A description of a static argument that is the same in every process and changes with
    anything its program can depend on (see the module docstring), or None."""
    if value is None or type(value) in (bool, int, float, str):
        return repr(value)
    if type(value) in (tuple, list):
        parts = [describe(v) for v in value]
        return None if any(p is None for p in parts) else f"{type(value).__name__}({', '.join(parts)})"
    if type(value) is dict:
        if not all(type(k) is str for k in value):
            return None
        inner = describe(tuple(sorted(value.items())))
        return None if inner is None else f"dict{inner}"
    if isinstance(value, (np.ndarray, np.generic)) or (
            isinstance(value, jax.Array) and not isinstance(value, jax.core.Tracer) and _single_device(value)):
        return _describe_array(value)
    if isinstance(value, functools.partial):
        inner = describe(value.func)
        args = describe(value.args)
        kw = describe(tuple(sorted(value.keywords.items())))
        return None if None in (inner, args, kw) else f"partial({inner}, {args}, {kw})"
    if inspect.isfunction(value):
        return f"{value.__module__}.{value.__qualname__}" if _package_object(value) else None
    if (dataclasses.is_dataclass(value) and not isinstance(value, type) and type(value).__dataclass_params__.frozen
            and _package_object(type(value))):
        fields = [(f.name, describe(getattr(value, f.name))) for f in dataclasses.fields(value)]
        if any(d is None for _, d in fields):
            return None
        cls = type(value)
        return f"{cls.__module__}.{cls.__qualname__}({', '.join(f'{n}={d}' for n, d in fields)})"
    return None


def _describe_array(value) -> str | None:
    """dtype, shape and sha256 of an array's bytes; None for object arrays."""
    kind = "scalar" if isinstance(value, np.generic) else "jax" if isinstance(value, jax.Array) else "ndarray"
    array = np.ascontiguousarray(np.asarray(value))
    if array.dtype.hasobject:
        return None
    return f"{kind}({array.dtype.str}, {array.shape}, {hashlib.sha256(array.tobytes()).hexdigest()})"


def _in_package(module: Any) -> bool:
    return bool(_PACKAGE) and isinstance(module, str) and (module == _PACKAGE or module.startswith(f"{_PACKAGE}."))


def _package_object(obj) -> bool:
    """Whether ``obj`` is what its module and qualified name give, in a module of this package."""
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", "<")
    if not _in_package(module) or "<" in qualname:  # a lambda or a closure
        return False
    found = sys.modules.get(module)
    for part in qualname.split("."):
        found = getattr(found, part, None)
    return found is obj


def _code_digest(fun: Callable) -> str | None:
    """What the key needs of a staged function's code: nothing more for one of this package (its
    source is in every key), else the sha256 of its source file, or of its code object when it
    has no file; None (never cached) for a callable without code."""
    if _in_package(getattr(fun, "__module__", None)):
        return "package"
    code = getattr(fun, "__code__", None)
    if code is None:
        return None
    try:
        return "file " + hashlib.sha256(Path(code.co_filename).read_bytes()).hexdigest()
    except (OSError, ValueError):
        return "code " + hashlib.sha256(marshal.dumps(code)).hexdigest()


@functools.cache
def _source_digest() -> str:
    """sha256 of every ``.py`` file of the package (path and contents)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()
