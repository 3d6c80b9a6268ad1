"""Several processes, one run: ``jax.distributed`` set up for the app, and host read-backs.

One process per host (or per GPU) calls :func:`initialize` before anything touches a
device; every device of every process then appears in ``jax.devices()``, and a mesh
over all of them spans the processes (the counting's ``psum`` runs across them). On CPU
the cross-process collectives are gloo's.

Every process runs the same program on the same data (the same seed), so host values
are the same everywhere; :func:`host_array` reads a global array back on any process,
including one whose shards live partly on other processes' devices (where
``np.asarray`` raises). Only the writer (:func:`is_writer`, process 0) writes files.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import time

import jax
import numpy as np

from sensorimotor_jax._checks import is_integer

log = logging.getLogger(__name__)

__all__ = ["MAX_INITIALIZATION_TIMEOUT", "check_settings", "initialize", "is_writer", "process_count",
           "agree_with_writer", "device_mesh", "host_array", "place", "same_on_every_process", "describe"]


MAX_INITIALIZATION_TIMEOUT = 86400  # seconds (a day)


def check_settings(coordinator_address, num_processes, process_id) -> None:
    """Refuse settings that cannot form a cluster. Each may be None: JAX then detects it
    from the cluster's environment (SLURM, Open MPI, TPU), e.g. all three on SLURM, or all
    but the address to pick the coordinator's port.

    Args:
      coordinator_address: ``"host:port"`` of process 0's coordinator, or None.
      num_processes: processes in the run (>= 1), or None.
      process_id: this process's index in [0, num_processes), or None.

    Raises:
      ValueError: naming the setting and how to fix it.
    """
    for name, value in (("num_processes", num_processes), ("process_id", process_id)):
        if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
            raise ValueError(f"initialize.{name} must be an integer or None; got {value!r}.")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"initialize.num_processes must be >= 1; got {num_processes}.")
    if process_id is not None and process_id < 0:
        raise ValueError(f"initialize.process_id must be >= 0; got {process_id}.")
    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise ValueError(
            f"initialize.process_id must be in [0, {num_processes}) (num_processes = {num_processes}); "
            f"got {process_id}."
        )
    if coordinator_address is not None:
        _check_address(coordinator_address)


def _check_address(address) -> None:
    """``host:port`` (or ``[v6]:port``) with a port in 1..65535."""
    bad = ValueError(
        f"initialize.coordinator_address must be host:port, the address of process 0 and a free port "
        f"(e.g. 127.0.0.1:12345, or [::1]:12345); got {address!r}."
    )
    if not isinstance(address, str) or ":" not in address:
        raise bad
    host, _, port = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise bad from None
    elif not host or ":" in host or any(c.isspace() or c in "/[]" for c in host):
        raise bad
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise bad


def _split_address(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    return (host[1:-1] if host.startswith("[") else host), int(port)


def _wait_for_coordinator(address: str, timeout: float) -> None:
    """Return once ``address`` accepts a TCP connection; raise ValueError after ``timeout`` seconds.

    JAX itself aborts the process (no exception) when it cannot reach the coordinator in time.
    """
    host, port = _split_address(address)
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(1.0, left))):
                return
        except OSError as e:
            if time.monotonic() + 0.2 >= deadline:
                raise ValueError(
                    f"initialize.enabled is true, but no coordinator answered at {address} within "
                    f"initialize.initialization_timeout = {timeout:g} s ({e.strerror or e}): start process 0 "
                    f"(initialize.process_id = 0) with the same initialize.coordinator_address, or raise the timeout."
                ) from None
        time.sleep(0.2)


def initialize(enabled: bool, coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, initialization_timeout: int = 300) -> None:
    """Join the run's processes with ``jax.distributed.initialize`` (nothing when not ``enabled``).

    ``initialization_timeout``: seconds to wait for the coordinator and the other processes
    (JAX's ``initialization_timeout``). A process other than 0 with a known coordinator
    address first waits for that address to accept connections, and raises a ValueError
    naming it when it does not in time (JAX would abort the process).

    Must run before anything initialises a JAX backend (``jax.devices()``, a computation).
    With the three settings None, JAX detects the cluster (SLURM, Open MPI, TPU). The CPU
    backend's collectives are set to gloo first (unless another implementation was chosen,
    e.g. ``JAX_CPU_COLLECTIVES_IMPLEMENTATION=mpi``): the flag is read when the CPU backend
    is created, so it has no effect afterwards.

    Raises:
      ValueError: bad settings (:func:`check_settings`), or a cluster that could not be
        joined, in one line.
    """
    if not enabled:
        return
    check_settings(coordinator_address, num_processes, process_id)
    if not is_integer(initialization_timeout) or not 1 <= initialization_timeout <= MAX_INITIALIZATION_TIMEOUT:
        raise ValueError(f"initialize.initialization_timeout must be an integer between 1 and "
                         f"{MAX_INITIALIZATION_TIMEOUT} (seconds); got {initialization_timeout!r}.")
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    start = time.monotonic()
    if coordinator_address is not None and process_id is not None and process_id != 0:
        _wait_for_coordinator(coordinator_address, initialization_timeout)
    left = max(1, round(initialization_timeout - (time.monotonic() - start)))
    log.info("joining the run's processes (coordinator %s, %s processes, process id %s; timeout %d s)",
             coordinator_address or "detected", num_processes or "detected",
             "detected" if process_id is None else process_id, left)
    try:
        jax.distributed.initialize(coordinator_address, num_processes, process_id, initialization_timeout=left)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        how = ("check that process 0 runs and listens on initialize.coordinator_address, and that every "
               "process gives the same address and initialize.num_processes") if coordinator_address is not None else \
            ("on one machine, set initialize.coordinator_address, initialize.num_processes and "
             "initialize.process_id; on a cluster, launch one process per host or GPU (e.g. SLURM tasks)")
        raise ValueError(f"initialize.enabled is true, but jax.distributed.initialize() failed ({first}): "
                         f"{how}.") from None


def describe() -> str:
    """``process i of n; l local and g global devices`` (starts the backend)."""
    return (f"process {jax.process_index()} of {jax.process_count()}; {jax.local_device_count()} local and "
            f"{jax.device_count()} global devices")


def process_count() -> int:
    """Processes in the run (1 without ``jax.distributed``; does not start a backend then)."""
    return jax.process_count() if jax.distributed.is_initialized() else 1


def is_writer() -> bool:
    """Whether this process writes the run's files: process 0, or the only process."""
    return not jax.distributed.is_initialized() or jax.process_index() == 0


def agree_with_writer(ok: bool) -> bool:
    """Process 0's ``ok``, on every process (a collective); ``ok`` itself with one process."""
    if process_count() == 1:
        return bool(ok)
    from jax.experimental import multihost_utils

    return bool(np.asarray(multihost_utils.broadcast_one_to_all(np.int32(bool(ok)))))


def device_mesh(n_devices: int | None = None):
    """A 1-D mesh named ``"devices"`` over the first ``n_devices`` devices (None: all).

    With ``jax.distributed.initialize()`` this spans every host's devices.
    """
    devices = jax.devices()
    n = len(devices) if n_devices in (None, 0) else int(n_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n_devices} devices, but {len(devices)} are available: {devices}.")
    return jax.sharding.Mesh(np.asarray(devices[:n]), ("devices",))


def host_array(x) -> np.ndarray:
    """``x`` as a NumPy array on this process, whatever devices its shards live on.

    A fully addressable array (all of it on this process's devices) or a fully
    replicated one is read from a local copy; otherwise the shards are gathered from
    every process (a collective: every process must call this for the same array).
    NumPy input is returned as it is.
    """
    if not isinstance(x, jax.Array):
        return np.asarray(x)
    if x.is_fully_addressable:
        return np.asarray(x)
    if x.is_fully_replicated:
        return np.asarray(x.addressable_data(0))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def place(tree, sharding: jax.sharding.Sharding):
    """``jax.device_put(tree, sharding)``, also onto devices of other processes.

    ``device_put`` refuses a sharding with devices of other processes. Every process
    holds the same values here, so each builds its own shards of the global array from
    its local copy (``jax.make_array_from_callback``); a leaf already laid out so is kept.
    Leaves: NumPy or JAX arrays (PRNG keys too) and scalars.
    """
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(x):
        if isinstance(x, jax.Array):
            if x.sharding.is_equivalent_to(sharding, x.ndim):
                return x
            if not x.is_fully_addressable:  # another global layout: let XLA move it
                return jax.device_put(x, sharding)  # a reshard across processes (XLA moves it)
            if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                x = np.asarray(x)  # slices of it are then host copies, not device ops
        else:
            x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


def same_on_every_process(value, what: str) -> None:
    """Raise ValueError unless every process passes equal ``value`` (a small array or tree).

    A collective: every process must call it. Nothing happens with one process.
    """
    if process_count() == 1:
        return
    from jax.experimental import multihost_utils

    try:
        multihost_utils.assert_equal(value, fail_message=what)
    except AssertionError as e:
        raise ValueError(str(e).strip().splitlines()[0]) from None
