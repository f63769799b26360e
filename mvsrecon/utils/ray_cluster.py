"""What every ``--executor ray`` stage shares (SfM's features and matches, the depth stage's
views): the option check, importing Ray with an install hint, and joining the cluster.

It sits below both stages (SfM is below depth in the layers), so neither imports the other's
executor. Ray is imported here on use only: it is an optional dependency
(``pip install 'mvsrecon[ray]'``).
"""
from __future__ import annotations

import contextlib
import importlib.util
import logging
import re
import socket
from typing import Any, Iterator

from ..errors import DependencyError, InputError

EXECUTORS = ("local", "ray")
INSTALL = "pip install 'mvsrecon[ray]'"
UNREACHABLE = ("start the cluster (`ray start --head` on the head), check --ray-address HEAD:PORT and, where the "
               "cluster uses token authentication, that ~/.ray/auth_token here holds its token")


def check_executor(executor: str, ray_address: str | None) -> None:
    """InputError naming --executor for a name other than local or ray, or --ray-address without ray."""
    if executor not in EXECUTORS:
        raise InputError(f"unknown --executor {executor!r}", fix="use --executor local or --executor ray")
    if executor == "local" and ray_address:
        raise InputError("--ray-address is for --executor ray", fix="add --executor ray, or drop --ray-address")
    ray_host_port(ray_address)


def ray_host_port(address: str | None) -> tuple[str, int] | None:
    """(host, port) of a ``--ray-address`` HOST:PORT or ray://HOST:PORT; None for none, auto or
    local (``ray.init``'s own forms); an InputError naming the flag for anything else."""
    if address in (None, "", "auto", "local"):
        return None
    m = re.fullmatch(r"(?:ray://)?(\[[0-9a-fA-F:.]+\]|[^\s:/\[\]]+):(\d{1,5})", address)
    if not m or not 0 < int(m.group(2)) < 65536:
        raise InputError(f"--ray-address must be HOST:PORT (or ray://HOST:PORT, auto), got {address!r}",
                         fix="the head's address and port, as `ray start --head --port 6379` prints it, e.g. "
                             "--ray-address 192.168.1.10:6379")
    return m.group(1).strip("[]"), int(m.group(2))


def import_ray() -> Any:
    """The ``ray`` module, or a DependencyError with the command that installs it."""
    try:
        import ray
    except ImportError as e:
        raise DependencyError(f"--executor ray needs Ray, which is not installed ({e})", fix=INSTALL) from e
    return ray


def check_reachable(address: str | None) -> None:
    """An InputError when nothing listens at a HOST:PORT ``address`` (``ray.init`` would retry for minutes)."""
    where = ray_host_port(address)
    if where is None:
        return  # ray.init's own forms (none, auto, local) are its to check
    try:
        socket.create_connection(where, timeout=5).close()
    except OSError as e:
        raise InputError(f"nothing answers at the Ray address {address} ({e.strerror or e})",
                         fix=UNREACHABLE) from None


def check_cluster(executor: str, ray_address: str | None) -> None:
    """Everything an ``--executor ray`` run can check before work starts: the options, that Ray
    is installed, that something answers at ``ray_address``."""
    check_executor(executor, ray_address)
    if executor == "ray":
        if importlib.util.find_spec("ray") is None:  # found, not imported: importing takes seconds
            raise DependencyError("--executor ray needs Ray, which is not installed", fix=INSTALL)
        check_reachable(ray_address)


@contextlib.contextmanager
def joined(address: str | None) -> Iterator[Any]:
    """The ``ray`` module, connected to the cluster at ``address`` for the block (None: the local
    instance, or a new one, as ``ray.init()`` does). Disconnects on leaving only when this block
    connected: a caller already connected stays so."""
    ray = import_ray()
    connected = not ray.is_initialized()
    if connected:
        try:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        except ConnectionError as e:  # also a missing or wrong auth token
            raise InputError(f"cannot reach the Ray cluster at {address or 'this machine'}: {e}",
                             fix=UNREACHABLE) from e
    try:
        yield ray
    finally:
        if connected:
            ray.shutdown()
