"""Products on disk: ``<products root>/<flight>/<asset>/``, written whole or not at all.

A cloud is ``<asset>.laz`` (LAZ 1.4, attributes as extra bytes), a table ``<asset>.parquet``; a
dict of named products is one file each — ``<name>.laz`` (cloud), ``<name>.parquet`` (table),
``<name>.png`` (figure, bytes), and bytes under a name with its own suffix (``weights.safetensors``,
``model.json``, ``splats.ply``, ``splats.spz``) as that file. A product too large for memory (the
tiled group's: a file per tile and an index) is a ``ProductFolder`` the asset wrote itself at
``staging_folder``'s path, swapped in whole; an input declared with ``metadata={"kind": "folder"}``
gets that product's folder (a ``Path``), not its contents. Read back, each part is keyed as the
asset named it (``weights.safetensors``; ``plan_view`` for a figure); an input declared with ``metadata={"part": name}`` reads only that one,
with ``metadata={"kind": "cloud"}`` only the clouds. Each product folder is first written under a
temporary name and swapped in by rename, so a failed write leaves the previous product intact.
Nothing is pickled.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from contextlib import ExitStack
from pathlib import Path
from typing import NamedTuple

import dagster as dg
import pandas as pd
from pydantic import PrivateAttr

from gaussianfusion_assets.locks import held_here, products_lock
from gaussianfusion_assets.resources import MlflowTracker
from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import GaussianFusionError
from gaussianfusion_core.io import read_las, write_las
from gaussianfusion_core.io.atomic import FOLDER_MODE, RETIRED, replace_folder


#: The output metadata key under which ``report`` leaves the asset's MLflow run id.
MLFLOW_RUN_ID = "mlflow_run_id"
#: Byte products kept under their own name; read back as bytes. A name with a folder in it
#: ("rgb_colmap/cameras.bin") is kept in that sub-folder (a COLMAP model is a folder of files).
BYTES_SUFFIXES = (".safetensors", ".json", ".ply", ".spz", ".txt", ".bin", ".html")
#: The part of a product that measures its run (seconds, peak RAM, points/s): ``timing.parquet`` or
#: ``timing.json``. Every other file of a product is the same bytes for the same inputs and seeds.
TIMING_PART = "timing"
#: The report asset's page shows every stage's run measures, so it too differs from run to run.
MEASURED_PRODUCTS = ("report",)


def product_hashes(products_root: str | Path) -> dict[str, str]:
    """SHA-256 of every product file under ``products_root``, by path relative to it (sorted),
    the run-measuring ``timing`` parts and ``MEASURED_PRODUCTS`` left out."""
    import hashlib

    root = Path(products_root)
    files = sorted(path for path in root.rglob("*") if path.is_file() and path.stem != TIMING_PART
                   and path.parent.name not in MEASURED_PRODUCTS
                   and not any(part.startswith(".") for part in path.relative_to(root).parts))
    return {path.relative_to(root).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest() for path in files}


def product_folder(products_root: str | Path, flight_id: str, asset: str) -> Path:
    return Path(products_root) / flight_id / asset


class ProductFolder(NamedTuple):
    """A product an asset wrote as a folder of its own (at ``ProductsIOManager.staging_folder``'s
    path), which the IO manager puts in the product's place whole."""

    path: Path


def write_product(folder: Path, asset: str, value: object) -> list[Path]:
    """Write an asset's value into ``folder`` atomically; returns the files written."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    os.chmod(staging, FOLDER_MODE)
    try:
        _write_parts(staging, folder, asset, value)
    except OSError as error:
        if error.errno == errno.ENOSPC or "No space left on device" in str(error):
            raise ProductWriteError(f"{folder}: the disk is full (no space left on device) while writing this "
                                    "product; the previous product is intact") from None
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return sorted(path for path in folder.rglob("*") if path.is_file())


def _put_folder(made: Path, folder: Path) -> list[Path]:
    """The folder an asset made (``ProductFolder``) in the product's place; returns its files."""
    if made.parent != folder.parent or not made.is_dir():
        raise ProductWriteError(f"{made}: not a product folder made beside {folder}")
    replace_folder(made, folder)
    return sorted(path for path in folder.rglob("*") if path.is_file())


class ProductWriteError(GaussianFusionError):
    """A product could not be written (the disk is full): the previous one stays in place."""


def _write_parts(staging: Path, folder: Path, asset: str, value: object) -> None:
    """Each part of ``value`` into ``staging``, then ``staging`` swapped in for ``folder``."""
    for name, part in (value.items() if isinstance(value, dict) else [(asset, value)]):
        if isinstance(part, PointCloud):
            write_las(part, staging / f"{name}.laz", las14=True)
        elif isinstance(part, pd.DataFrame):
            part.to_parquet(staging / f"{name}.parquet", index=False)
        elif isinstance(part, bytes) and isinstance(value, dict):
            target = staging / (name if Path(name).suffix in BYTES_SUFFIXES else f"{name}.png")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(part)
        else:
            raise TypeError(f"asset {asset!r} returned {type(part).__name__}, which has no product format")
    replace_folder(staging, folder)


def withdraw_product(folder: Path) -> bool:
    """Remove a product folder whole: renamed out of sight first (``.<asset>.withdrawn``, which
    ``recover_products`` removes if a crash leaves it). Returns whether there was one."""
    if not folder.is_dir():
        return False
    hidden = folder.with_name(f".{folder.name}.withdrawn")
    shutil.rmtree(hidden, ignore_errors=True)
    os.replace(folder, hidden)
    shutil.rmtree(hidden, ignore_errors=True)
    return True


def recover_products(products_root: str | Path) -> list[str]:
    """Undo what a crash (kill -9, power loss) can leave of ``write_product``: a staging folder
    (``.<asset>.<random>``) is removed; a previous product set aside (``.<asset>.retired``) goes
    back in place when no product took it, else is removed. So every product is the previous one
    or the new one. Returns one line per repair."""
    repairs = []
    for flight in sorted(path for path in Path(products_root).iterdir() if path.is_dir()) \
            if Path(products_root).is_dir() else []:
        for entry in sorted(path for path in flight.iterdir() if path.is_dir() and path.name.startswith(".")):
            if entry.name.endswith(RETIRED) and not (product := flight / entry.name[1:-len(RETIRED)]).exists():
                os.replace(entry, product)
                repairs.append(f"{product}: the previous product put back (a write was interrupted)")
            else:
                shutil.rmtree(entry, ignore_errors=True)
                repairs.append(f"{entry}: an interrupted write's leftovers removed")
    return repairs


def read_product(folder: Path, asset: str, part: str | None = None, kind: str | None = None) -> object:
    """Read back what ``write_product`` wrote; ``part``: only that named product of a dict;
    ``kind="cloud"``: only its clouds; ``kind="files"``: only its byte files (JSON, COLMAP text …);
    ``kind="tables"``: only its tables."""
    if (folder / f"{asset}.parquet").is_file():
        return pd.read_parquet(folder / f"{asset}.parquet")
    if (folder / f"{asset}.laz").is_file():
        return read_las(folder / f"{asset}.laz")
    readers = _READERS[kind]
    # each part under the name the asset gave it: byte files with their suffix, the rest by stem
    files = sorted(path for path in folder.rglob("*") if path.is_file() and not path.name.startswith(".")) \
        if folder.is_dir() else []
    parts = {_part_name(folder, path): readers[path.suffix](path) for path in files
             if path.suffix in readers and (path.parent == folder or path.suffix in BYTES_SUFFIXES)
             and part in (None, _part_name(folder, path))}
    if not parts and not (kind == "files" and folder.is_dir()):
        raise FileNotFoundError(f"{folder}: no product found; materialize {asset!r} first")
    return parts if part is None else parts[part]


_BYTES_READERS = {suffix: Path.read_bytes for suffix in BYTES_SUFFIXES}
#: What each kind of input reads: everything, only the clouds, only the byte files, only the tables.
_READERS = {None: {".laz": read_las, ".parquet": pd.read_parquet, ".png": Path.read_bytes, **_BYTES_READERS},
            "cloud": {".laz": read_las}, "files": _BYTES_READERS, "tables": {".parquet": pd.read_parquet}}


def _part_name(folder: Path, path: Path) -> str:
    return path.relative_to(folder).as_posix() if path.suffix in BYTES_SUFFIXES else path.stem


class ProductsIOManager(dg.ConfigurableIOManager):
    """Maps each (asset, flight partition) to its product folder, and ends the asset's MLflow run
    (``mlflow_run_id`` in its output metadata) once the product is in place: FINISHED, or FAILED
    when the product could not be written (the previous product then stays)."""

    products_root: str
    mlflow: MlflowTracker
    _lock: ExitStack | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        """A run Dagster launched itself (UI, sensor, schedule) holds the products root's lock
        shared while its step runs (``locks``): it waits for a ``materialize``, and one waits for it."""
        if held_here(self.products_root):
            return

        def on_wait():
            if context.log:
                context.log.info(f"waiting for the materialize that holds {self.products_root}")

        self._lock = ExitStack()
        self._lock.enter_context(products_lock(self.products_root, on_wait, shared=True))

    def teardown_after_execution(self, context: dg.InitResourceContext) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def staging_folder(self, flight_id: str, asset: str) -> Path:
        """Where an asset writes a ``ProductFolder`` (not made yet): hidden in the flight's products
        (``.<asset>.<random>.made``; ``recover_products`` removes one a crash leaves), on the product's
        filesystem so that it is renamed into place."""
        flight = Path(self.products_root) / flight_id
        flight.mkdir(parents=True, exist_ok=True)
        return flight / f".{asset}.{os.urandom(6).hex()}.made"

    def _folder(self, context) -> tuple[Path, str]:
        asset = context.asset_key.path[-1]
        return product_folder(self.products_root, context.partition_key, asset), asset

    def handle_output(self, context: dg.OutputContext, obj: object) -> None:
        folder, asset = self._folder(context)
        run_id = context.output_metadata.get(MLFLOW_RUN_ID)
        run_id = getattr(run_id, "value", run_id)
        try:
            files = _put_folder(obj.path, folder) if isinstance(obj, ProductFolder) else write_product(folder, asset, obj)
        except BaseException:
            if run_id:
                self.mlflow.end_run(run_id, "FAILED")
            raise
        if run_id:
            self.mlflow.end_run(run_id, "FINISHED")
        context.add_output_metadata({
            "path": dg.MetadataValue.path(str(folder)),
            "files": ", ".join(path.relative_to(folder).as_posix() for path in files),
            "bytes": sum(path.stat().st_size for path in files),
        })

    def load_input(self, context: dg.InputContext) -> object:
        """The upstream product; an input whose metadata names a ``part`` gets only that file, one
        whose metadata says ``kind: cloud`` only the clouds; one that says ``if_made`` an empty
        dict when there is no product (an asset the flight does not make)."""
        folder, asset = self._folder(context)
        metadata = context.definition_metadata or {}
        if metadata.get("if_made") and not folder.is_dir():
            return {}
        if metadata.get("kind") == "folder":
            if not folder.is_dir():
                raise FileNotFoundError(f"{folder}: no product found; materialize {asset!r} first")
            return folder
        return read_product(folder, asset, metadata.get("part"), metadata.get("kind"))
