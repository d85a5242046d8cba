"""Ray, optional: the one place that imports it, connects to a cluster or starts a local one.

``--backend local`` (the default) never imports Ray. ``--backend ray`` needs the ``cluster``
extra (``pip install 'craft-belief[cluster]'``) on the driver and the same installation of this
package on every worker node: tasks and actors import ``craft_data`` and ``pipelines`` there.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket

from craft_data.benchmarks import TaskVariations
from craft_data.vector_env import MetaVectorEnv

BACKENDS = ("local", "ray")
INSTALL_HINT = "pip install 'craft-belief[cluster]'"
CONNECT_TIMEOUT_S = 10


def check_backend(backend: str, ray_address: str | None) -> None:
    """Refuse a backend this machine cannot run, before anything starts (config validation):
    an unknown one, Ray not installed, an address that is malformed or where nothing listens."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown --backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if ray_address is not None and backend != "ray":
        raise ValueError("--ray-address needs --backend ray")
    if ray_address is not None and ray_address != "auto" and _host_port(ray_address) is None:
        raise ValueError(f"--ray-address takes auto or HOST:PORT, got {ray_address!r}")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(f"--backend ray needs Ray, which is not installed: {INSTALL_HINT}")
    if ray_address is not None and ray_address != "auto":
        _check_reachable(ray_address)


def _host_port(address: str) -> tuple[str, int] | None:
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    return (host, int(port)) if sep and host and port.isdigit() else None


def _check_reachable(address: str) -> None:
    """Fail in seconds where nothing listens: Ray itself retries for minutes."""
    host, port = _host_port(address)
    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ValueError(f"cannot connect to Ray at {address}: {e.strerror or e} (is the "
                         "cluster up? `ray start --head` on its head node)") from None


def import_ray():
    """The ``ray`` module, or a ValueError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ValueError(f"--backend ray needs Ray, which is not installed: {INSTALL_HINT}"
                         ) from None
    return ray


def init_ray(address: str | None = None):
    """Connect this process to Ray once and return the module.

    ``address``: ``auto`` (the cluster this machine belongs to, started with ``ray start``) or
    ``HOST:PORT`` of a cluster's head; None: ``$RAY_ADDRESS`` if set, else a new local instance
    over this machine's cores. Nothing happens when this process is already connected (a
    notebook's or a test's own ``ray.init``).
    """
    ray = import_ray()
    if ray.is_initialized():
        return ray
    options: dict = dict(logging_level=logging.WARNING, configure_logging=True)
    if address is None and not os.environ.get("RAY_ADDRESS"):
        options["include_dashboard"] = False  # a local instance for this run alone
    try:
        ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, TimeoutError) as e:
        where = address or os.environ.get("RAY_ADDRESS") or "a new local instance"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"cannot connect to Ray ({where}): {first}") from None
    return ray


def env_workers(workers: int, num_envs: int) -> int:
    """Environment processes for ``--workers`` (0: one per core), never more than there are
    environments."""
    return min(workers or os.cpu_count() or 1, num_envs)


def make_vector_env(tasks: list[TaskVariations], *, num_envs: int, workers: int,
                    episodes_per_meta: int, max_steps: int, seed: int,
                    backend: str = "local", ray_address: str | None = None) -> MetaVectorEnv:
    """``MetaVectorEnv``'s environments in local worker processes, or in Ray actors (the same
    draws: environment k depends only on (seed, k))."""
    if backend == "ray":
        from craft_data.vector_env import RayVectorEnv

        init_ray(ray_address)
        return RayVectorEnv(tasks, num_envs, workers, episodes_per_meta, max_steps, seed)
    return MetaVectorEnv(tasks, num_envs, workers, episodes_per_meta, max_steps, seed)
