"""The devices a run uses: ``[parallel]`` of a config as a ``jax.sharding.Mesh``
(docs/design.md, "Scale and devices").

`devices_for` starts ``jax.distributed`` when asked (``[parallel] coordinator``, with
``num_processes`` and ``process_id``; or ``JAX_COORDINATOR_ADDRESS`` in the environment,
the rest then read by ``jax.distributed.initialize`` itself) and picks the first
``[parallel] devices`` of ``jax.devices()`` (``"all"``: every one, over every process).
`Devices.context` is the block a run's stages go in: a one-axis mesh (axis
``"devices"``) when more than one device is used (entered by
`shfit._internal.parallel.use_mesh`, which says why not ``jax.set_mesh``), under which
the chunked kernels shard the camera rays of the march and of the reference, the
directions of the dense and bounce sweeps, the samples' visibility and
the least-squares assembly; with one device nothing is entered and every kernel runs
exactly as without this module. `Devices.record` is ``metrics.json``'s ``devices``.

Bad input raises `shfit.app.config.ConfigError` (``shfit`` exits 2 with its one line):
a device count above the visible count, or a coordinator that is not ``host:port``,
does not resolve or (for a process other than 0) does not answer within the timeout
(`INIT_TIMEOUT_S`). XLA's distributed client aborts the process instead of raising when
the coordinator never answers, so `start_distributed` probes it first.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time

import jax
import numpy as np
from jax.sharding import AxisType, Mesh

from shfit._internal.parallel import AXIS, use_mesh
from shfit.app.config import Config, ConfigError, ParallelConfig

__all__ = ["Devices", "devices_for", "start_distributed", "INIT_TIMEOUT_S", "AXIS"]

#: Seconds ``jax.distributed.initialize`` waits for the coordinator and the other
#: processes before `start_distributed` gives up (JAX's own default is 300).
INIT_TIMEOUT_S = 120


@dataclasses.dataclass(frozen=True)
class Devices:
    """The devices of a run: ``devices`` (a tuple of ``jax.Device``) and ``mesh`` (the
    one-axis mesh over them, None for one device)."""

    devices: tuple
    mesh: Mesh | None

    @property
    def count(self) -> int:
        return len(self.devices)

    def context(self):
        """The block a run's stages go in: the kernels shard over ``mesh``
        (`shfit._internal.parallel.use_mesh`), or nothing for one device."""
        return use_mesh(self.mesh)

    def record(self) -> dict:
        """``metrics.json``'s ``devices``: the count, the kinds, the platform and the
        processes."""
        return dict(count=self.count,
                    kinds=sorted({str(d.device_kind) for d in self.devices}),
                    platform=str(self.devices[0].platform),
                    processes=int(jax.process_count()))


def _parallel(cfg) -> ParallelConfig:
    if isinstance(cfg, Config):
        return cfg.parallel
    if isinstance(cfg, ParallelConfig):
        return cfg
    raise TypeError(f"cfg={type(cfg).__name__}: expected a Config or a ParallelConfig")


def _host_port(address: str):
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def _probe(address: str, process_id: int | None, timeout_s: float) -> str | None:
    """Why ``address`` cannot serve as the coordinator, or None. Checked before
    ``jax.distributed.initialize`` because XLA's client aborts the whole process (a
    fatal log, SIGABRT) instead of raising when the coordinator never answers: the host
    must resolve, and a process other than 0 must reach the port within ``timeout_s``
    (process 0 starts the service there itself)."""
    hp = _host_port(address)
    if hp is None:
        return "expected host:port"
    host, port = hp
    try:
        socket.getaddrinfo(host, port)
    except OSError as e:
        return f"host {host!r} does not resolve ({e.strerror or e})"
    if process_id == 0 or process_id is None:
        return None
    deadline = time.monotonic() + float(timeout_s)
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return None
        except OSError as e:
            if time.monotonic() >= deadline:
                return (f"nothing answers at {host}:{port} within {timeout_s:g} s"
                        f" ({e.strerror or e})")
            time.sleep(0.2)


def start_distributed(cfg, *, timeout_s: int = INIT_TIMEOUT_S) -> bool:
    """``jax.distributed.initialize`` when ``[parallel] coordinator`` is set (with its
    ``num_processes`` and ``process_id``) or ``JAX_COORDINATOR_ADDRESS`` is in the
    environment; True when it ran (or had already). Must run before anything else
    touches a JAX device. A coordinator that is not ``host:port``, does not resolve, or
    (for a process other than 0) does not answer within ``timeout_s`` seconds raises
    `ConfigError` naming it."""
    pc = _parallel(cfg)
    env = os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not pc.coordinator and not env:
        return False
    if jax.distributed.is_initialized():
        return True
    if pc.coordinator:
        where = (f"[parallel] coordinator = {pc.coordinator!r} (num_processes ="
                 f" {pc.num_processes}, process_id = {pc.process_id})")
        why = _probe(pc.coordinator, int(pc.process_id), timeout_s)
    else:
        where = f"JAX_COORDINATOR_ADDRESS = {env!r}"
        why = _probe(env, None, timeout_s)
    if why is None:
        try:
            if pc.coordinator:
                jax.distributed.initialize(pc.coordinator, int(pc.num_processes),
                                           int(pc.process_id),
                                           initialization_timeout=int(timeout_s))
            else:
                jax.distributed.initialize(initialization_timeout=int(timeout_s))
        except Exception as e:  # noqa: BLE001 - XLA's runtime errors share no type
            why = (str(e).strip().splitlines() or [type(e).__name__])[0]
    if why is not None:
        raise ConfigError(f"{where}: cannot start jax.distributed: {why}")
    return True


def devices_for(cfg, *, timeout_s: int = INIT_TIMEOUT_S) -> Devices:
    """The `Devices` of ``cfg`` (a `Config` or its ``parallel``): `start_distributed`,
    then the first ``[parallel] devices`` of ``jax.devices()`` (``"all"``: all), with a
    one-axis mesh over them when there are several."""
    pc = _parallel(cfg)
    start_distributed(pc, timeout_s=timeout_s)
    visible = jax.devices()
    want = pc.devices
    if want == "all":
        chosen = tuple(visible)
    else:
        n = int(want)
        if n > len(visible):
            kinds = ", ".join(sorted({f"{d.platform}:{d.device_kind}" for d in visible}))
            raise ConfigError(f"[parallel] devices = {n}: only {len(visible)} visible"
                              f" ({kinds}); expected \"all\" or a count from 1 to"
                              f" {len(visible)}")
        chosen = tuple(visible[:n])
    if len(chosen) == 1:
        return Devices(chosen, None)
    mesh = Mesh(np.array(chosen, dtype=object), (AXIS,), axis_types=(AxisType.Auto,))
    return Devices(chosen, mesh)
