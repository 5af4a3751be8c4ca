"""Backend ``dji_sdk``: DJI's own Thermal SDK (``libdirp``) through ctypes, when a user has it.

Point ``DJI_THERMAL_SDK`` (or ``[sensor_clouds.thermal] dji_sdk``) at the folder holding
``libdirp.so`` (``libdirp.dll`` on Windows) and its plug-ins (``libv_iirp``, ``libv_girp``,
``libv_dirp``, ``libv_hirp``, their ``libv_list.ini`` and helper libraries), e.g. the SDK's
``tsdk-core/lib/linux/release_x64``. The helpers are loaded first from that folder, so no
``LD_LIBRARY_PATH`` is needed. Calls, as ``dirp_api.h`` declares them (structures packed to 1
byte): ``dirp_create_from_rjpeg``, ``dirp_get_rjpeg_resolution``,
``dirp_get_measurement_params(_range)``, ``dirp_set_measurement_params``, ``dirp_measure_ex``,
``dirp_get_original_raw``, ``dirp_destroy``.
"""

from __future__ import annotations

import ctypes
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.thermal.dji.sdk_names import SDK_FIELDS, from_sdk, present_ranges

LIBRARY = "libdirp.dll" if sys.platform == "win32" else "libdirp.so"
#: dirp_ret_code_e
RETURN_CODES = {-1: "out of memory", -2: "null pointer", -3: "invalid parameters", -4: "invalid raw data",
                -5: "invalid header", -6: "invalid curve", -7: "not an R-JPEG it can parse", -8: "wrong size",
                -9: "invalid handle", -10: "wrong input format", -11: "wrong output format",
                -12: "unsupported function", -13: "not ready", -14: "activation failed",
                -15: "invalid libv_list.ini", -16: "a camera plug-in (libv_*) did not load",
                -64: "unsupported super-resolution frame"}


class _Parameters(ctypes.Structure):
    _pack_ = 1
    _fields_ = [(name, ctypes.c_float) for name in SDK_FIELDS.values()]


class _Range(ctypes.Structure):
    _pack_ = 1
    _fields_ = [(f"{name}_{end}", ctypes.c_float) for name in SDK_FIELDS.values() for end in ("min", "max")]


class _Resolution(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("width", ctypes.c_int32), ("height", ctypes.c_int32)]


class DjiThermalSdk:
    name = "dji_sdk"
    approximate = False

    def __init__(self, library: ctypes.CDLL, path: Path):
        self.library, self.path = library, path
        self.description = f"DJI Thermal SDK ({path})"

    @staticmethod
    def load(folder: Path) -> "DjiThermalSdk":
        """The SDK in ``folder``; ``InputError`` naming it when it is not there or does not load."""
        library = folder / LIBRARY
        if not library.is_file():
            raise InputError(folder, f"DJI Thermal SDK folder without {LIBRARY}")
        return DjiThermalSdk(_load(library.resolve()), library)

    def open(self, data: bytes, path: Path) -> "_Handle":
        buffer = ctypes.create_string_buffer(data, len(data))  # must outlive the handle
        handle = ctypes.c_void_p()
        code = self.library.dirp_create_from_rjpeg(buffer, ctypes.c_int32(len(data)), ctypes.byref(handle))
        if code != 0:
            raise InputError(path, f"DJI Thermal SDK could not open the R-JPEG: {_reason(code)}")
        return _Handle(self.library, handle, buffer, path)


@lru_cache(maxsize=None)
def _load(library: Path) -> ctypes.CDLL:
    """libdirp with the folder's helper libraries loaded globally first (they depend on each
    other: load what loads, again, until nothing more does)."""
    folder = library.parent
    pending = sorted(p for p in folder.iterdir() if p != library and not p.name.startswith("libv_")
                     and (".so" in p.name or p.suffix == ".dll"))
    while pending:
        loaded = []
        for helper in pending:
            try:
                ctypes.CDLL(str(helper), mode=ctypes.RTLD_GLOBAL)
                loaded.append(helper)
            except OSError:
                continue
        if not loaded:
            break
        pending = [helper for helper in pending if helper not in loaded]
    try:
        sdk = ctypes.CDLL(str(library))
    except OSError as error:
        raise InputError(library, f"DJI Thermal SDK does not load ({error})") from None
    for name in ("dirp_create_from_rjpeg", "dirp_destroy", "dirp_get_rjpeg_resolution", "dirp_measure_ex",
                 "dirp_get_measurement_params", "dirp_set_measurement_params",
                 "dirp_get_measurement_params_range", "dirp_get_original_raw"):
        getattr(sdk, name).restype = ctypes.c_int32
    return sdk


def _reason(code: int) -> str:
    return f"{RETURN_CODES.get(code, 'error')} (code {code})"


class _Handle:
    def __init__(self, library, handle, buffer, path: Path):
        self.library, self.handle, self.buffer, self.path = library, handle, buffer, path
        resolution = _Resolution()
        self._call("dirp_get_rjpeg_resolution", ctypes.byref(resolution))
        self.shape = (resolution.height, resolution.width)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.library.dirp_destroy(self.handle)
        return False

    def _call(self, name: str, *args) -> None:
        code = getattr(self.library, name)(self.handle, *args)
        if code != 0:
            raise InputError(self.path, f"DJI Thermal SDK {name} failed: {_reason(code)}")

    def embedded(self) -> dict[str, float]:
        parameters = _Parameters()
        self._call("dirp_get_measurement_params", ctypes.byref(parameters))
        return from_sdk({name: getattr(parameters, name) for name in SDK_FIELDS.values()})

    def ranges(self) -> dict[str, tuple[float, float]]:
        found = _Range()
        self._call("dirp_get_measurement_params_range", ctypes.byref(found))
        return present_ranges({name: (getattr(found, f"{name}_min"), getattr(found, f"{name}_max"))
                               for name in SDK_FIELDS.values()})

    def set(self, parameters: dict[str, float]) -> None:
        values = _Parameters(*(parameters[ours] for ours in SDK_FIELDS))
        self._call("dirp_set_measurement_params", ctypes.byref(values))

    def celsius(self) -> np.ndarray:
        image = np.empty(self.shape, dtype=np.float32)
        self._call("dirp_measure_ex", image.ctypes.data_as(ctypes.POINTER(ctypes.c_float)), ctypes.c_int32(image.nbytes))
        return image

    def counts(self) -> np.ndarray | None:
        image = np.empty(self.shape, dtype=np.uint16)
        self._call("dirp_get_original_raw", image.ctypes.data_as(ctypes.POINTER(ctypes.c_uint16)),
                   ctypes.c_int32(image.nbytes))
        return image
