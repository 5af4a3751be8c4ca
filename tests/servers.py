"""Real servers that tests start themselves on 127.0.0.1 and stop after: PostgreSQL (Debian's
``postgresql``: ``initdb`` in a temporary folder, run as the ``postgres`` system user when the
tests run as root, since PostgreSQL refuses to run as root), and a Dask scheduler with worker
processes (``dask scheduler``, ``dask worker``), as a cluster's would be started by hand.
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: The superuser role ``initdb`` makes; trusted on 127.0.0.1 only (the server listens nowhere else).
ROLE = "gaussianfusion"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def postgres_binary(name: str) -> str:
    """``initdb`` / ``pg_ctl`` on the PATH, or Debian's ``/usr/lib/postgresql/<version>/bin``."""
    found = shutil.which(name) or next(iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), reverse=True)), None)
    if found is None:
        raise RuntimeError(f"{name} not found: install Debian's postgresql (make system-tools does)")
    return found


class PostgresServer:
    """One PostgreSQL cluster in a temporary folder, listening on 127.0.0.1:``port`` (and a Unix
    socket in that folder), until ``stop``. ``url(database)`` is SQLAlchemy's address of a
    database on it, made by ``create_database``."""

    def __init__(self) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="gaussianfusion-postgres-"))
        self.port = free_port()
        self._user = "postgres" if os.geteuid() == 0 else None   # PostgreSQL will not run as root
        if self._user:
            shutil.chown(self.folder, self._user)
        self.data = self.folder / "data"
        self._run(postgres_binary("initdb"), "-D", self.data, "-U", ROLE, "--auth=trust", "-E", "UTF8",
                  "--no-sync")
        self._run(postgres_binary("pg_ctl"), "-D", self.data, "-l", self.folder / "server.log", "-w", "-t", "60",
                  "-o", f"-h 127.0.0.1 -p {self.port} -k {self.folder} -c fsync=off", "start")

    def _run(self, *command) -> None:
        done = subprocess.run([str(part) for part in command], user=self._user, capture_output=True, text=True,
                              cwd=self.folder)
        if done.returncode:
            log = self.folder / "server.log"
            raise RuntimeError(f"{Path(str(command[0])).name} failed: {done.stderr.strip() or done.stdout.strip()}"
                               + (f"\n{log.read_text()}" if log.exists() else ""))

    def url(self, database: str, driver: str = "postgresql") -> str:
        return f"{driver}://{ROLE}@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(self.url("postgres"), autocommit=True) as connection:
            connection.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        try:
            self._run(postgres_binary("pg_ctl"), "-D", self.data, "-m", "fast", "-w", "stop")
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


class DaskServers:
    """``dask scheduler`` on 127.0.0.1:``port`` and ``workers`` ``dask worker`` processes (one
    thread each, no nanny: a killed worker stays dead) until ``stop``; ``address`` is what
    ``DASK_SCHEDULER_ADDRESS`` takes; ``worker_env``: the workers' environment variables besides ours."""

    def __init__(self, workers: int = 2, timeout: float = 60.0, worker_env: dict[str, str] | None = None) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="gaussianfusion-dask-"))
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        dask = [sys.executable, "-m", "dask"]
        self.processes = [self._start(dask + ["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                              "--no-dashboard"], "scheduler")]
        for i in range(workers):
            self.add_worker(f"worker-{i}", worker_env)
        from distributed import Client

        with Client(self.address, timeout=timeout) as client:
            client.wait_for_workers(workers, timeout=timeout)

    def add_worker(self, name: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        """One more ``dask worker`` process (its log ``<name>.log`` in ``folder``), stopped with the
        others, not waited for."""
        process = self._start([sys.executable, "-m", "dask", "worker", self.address, "--nthreads", "1", "--no-nanny",
                               "--no-dashboard", "--host", "127.0.0.1", "--local-directory", str(self.folder)], name, env)
        self.processes.append(process)
        return process

    def _start(self, command: list[str], name: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        process = subprocess.Popen(command, stdout=(self.folder / f"{name}.log").open("w"), stderr=subprocess.STDOUT,
                                   cwd=self.folder, env={**os.environ, **(env or {})})
        time.sleep(0.2)
        if process.poll() is not None:
            raise RuntimeError(f"dask {name} ended at once: {(self.folder / f'{name}.log').read_text()}")
        return process

    def worker_pids(self) -> dict[str, int]:
        """Each live worker's address → its process id, as the scheduler knows them."""
        from distributed import Client

        with Client(self.address) as client:
            return client.run(os.getpid)

    def stop(self) -> None:
        for process in reversed(self.processes):
            if process.poll() is None:
                process.terminate()
        for process in self.processes:
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
        shutil.rmtree(self.folder, ignore_errors=True)


class WorkerKiller(threading.Thread):
    """Watches the scheduler of ``servers`` (every 50 ms) and kills (SIGKILL) the first worker seen
    with a task whose key starts with ``prefix`` (a tile function's name: Dask's executor keys a task
    by its function), once; ``killed`` is then (that worker's address, its tasks' keys)."""

    def __init__(self, servers: DaskServers, prefix: str) -> None:
        super().__init__(daemon=True)
        self.servers, self.prefix = servers, prefix
        self.killed: tuple[str, list[str]] | None = None
        self.done = threading.Event()

    def run(self) -> None:
        from distributed import Client

        pids = self.servers.worker_pids()
        with Client(self.servers.address) as client:
            while not self.done.is_set():
                for address, keys in client.processing().items():
                    mine = [str(key) for key in keys if str(key).startswith(self.prefix)]
                    if mine:
                        os.kill(pids[address], signal.SIGKILL)
                        self.killed = (address, mine)
                        return
                time.sleep(0.05)

    def stop(self) -> None:
        self.done.set()
        self.join(timeout=10)
