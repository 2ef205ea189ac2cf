"""A minimal binding of Embree 4's C API: one triangle scene, and one-ray queries callable from numba.

embreex's ``run`` answers one query per Python call and returns a dict of six
fresh arrays, so each layer of a walk through see-through texels was a Python
round trip. Here the scene is built once through ctypes, and numba kernels
call ``rtcIntersect1``/``rtcOccluded1`` per ray themselves (``intersect``,
``occluded``), so a batch and all its layers stay in compiled code.

The library is the one embreex ships (``embreex.libs``), so the scene is the
same Embree build embreex would give; its symbols are made visible to numba's
linker (``llvmlite.binding.load_library_permanently``), which lets the
kernels that call them be cached like any other.

Layouts (``rtcore_ray.h``, 16-byte aligned): RTCRay is org xyz, tnear, dir xyz,
time, tfar, mask, id, flags (12 x 4 bytes); RTCHit follows at float 12:
Ng xyz, u, v, primID, geomID, instID (and instPrimID in builds with instance
arrays). ``sim.tracer_kernels.ray_buffer`` holds 32 floats, room for all of them.
"""

from __future__ import annotations

import ctypes
import glob
import os

import embreex
import llvmlite.binding as llvm
import numpy as np
from numba import types


def _library() -> str:
    here = os.path.dirname(embreex.__file__)
    found = sorted(glob.glob(os.path.join(here, os.pardir, "embreex.libs", "libembree4*.so*"))
                   + glob.glob(os.path.join(here, "libembree4*.so*")))
    if not found:
        raise ImportError(f"sim.embree: no libembree4 shared library beside embreex ({here})")
    return os.path.realpath(found[0])


LIBRARY = _library()
llvm.load_library_permanently(LIBRARY)
_lib = ctypes.CDLL(LIBRARY)
_u64 = ctypes.c_uint64
for _name, _args, _res in [
        ("rtcNewDevice", [ctypes.c_char_p], _u64), ("rtcGetDeviceError", [_u64], ctypes.c_int),
        ("rtcNewScene", [_u64], _u64), ("rtcSetSceneFlags", [_u64, ctypes.c_int], None),
        ("rtcSetSceneBuildQuality", [_u64, ctypes.c_int], None), ("rtcNewGeometry", [_u64, ctypes.c_int], _u64),
        ("rtcSetSharedGeometryBuffer", [_u64, ctypes.c_int, ctypes.c_uint, ctypes.c_int, _u64, ctypes.c_size_t,
                                        ctypes.c_size_t, ctypes.c_size_t], None),
        ("rtcCommitGeometry", [_u64], None), ("rtcAttachGeometry", [_u64, _u64], ctypes.c_uint),
        ("rtcReleaseGeometry", [_u64], None), ("rtcCommitScene", [_u64], None), ("rtcReleaseScene", [_u64], None)]:
    _f = getattr(_lib, _name)
    _f.argtypes, _f.restype = _args, _res

_BUFFER_INDEX, _BUFFER_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_GEOMETRY_TRIANGLE = 0
_BUILD_QUALITY_MEDIUM = 1
#: Not RTC_SCENE_FLAG_ROBUST: its watertight traversal cost 25-40 % of the ray rate on the MicroScene, and the
#: seams it closes let about 1 ray in 500 000 through (measured on MISI's primary rays).
_SCENE_FLAGS = 0
INVALID = 0xFFFFFFFF

_DEVICE = 0  # one device per process, made on first use and kept for the process's life


def _device() -> int:
    global _DEVICE
    if not _DEVICE:
        _DEVICE = _lib.rtcNewDevice(None)
        if not _DEVICE:
            raise RuntimeError("sim.embree: rtcNewDevice failed")
    return _DEVICE


class TriangleScene:
    """One committed Embree scene of a triangle mesh; ``handle`` is what the numba kernels take.

    The vertex and index arrays are shared with Embree (not copied), so they are held here for the
    scene's life; the vertices are padded to 16 bytes, as Embree reads each one as four floats.
    """

    def __init__(self, vertices, faces):
        dev = _device()
        self._vertices = np.zeros((len(vertices), 4), np.float32)
        self._vertices[:, :3] = vertices
        self._faces = np.ascontiguousarray(faces, np.uint32)
        scene = _lib.rtcNewScene(dev)
        _lib.rtcSetSceneFlags(scene, _SCENE_FLAGS)
        _lib.rtcSetSceneBuildQuality(scene, _BUILD_QUALITY_MEDIUM)
        geom = _lib.rtcNewGeometry(dev, _GEOMETRY_TRIANGLE)
        _lib.rtcSetSharedGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, self._vertices.ctypes.data, 0, 16,
                                        len(self._vertices))
        _lib.rtcSetSharedGeometryBuffer(geom, _BUFFER_INDEX, 0, _FORMAT_UINT3, self._faces.ctypes.data, 0, 12,
                                        len(self._faces))
        _lib.rtcCommitGeometry(geom)
        _lib.rtcAttachGeometry(scene, geom)
        _lib.rtcReleaseGeometry(geom)
        _lib.rtcCommitScene(scene)
        err = _lib.rtcGetDeviceError(dev)
        if err:
            _lib.rtcReleaseScene(scene)
            raise RuntimeError(f"sim.embree: building the scene failed (RTCError {err})")
        self.handle = int(scene)

    def __reduce__(self):
        # The handle is an address in this process: a copy elsewhere would point at nothing.
        raise TypeError("sim.embree.TriangleScene cannot be pickled; build it where it is traced")

    def __del__(self):
        if getattr(self, "handle", 0) and _lib is not None:  # _lib may be gone at interpreter exit
            _lib.rtcReleaseScene(self.handle)
            self.handle = 0


#: The two queries, as numba sees them (scene, RTCRayHit* or RTCRay*, args* = NULL); the kernels that call them
#: live in ``sim.tracer_kernels``, whose cache numba keys on that file alone.
intersect1 = types.ExternalFunction("rtcIntersect1", types.void(types.uint64, types.uint64, types.uint64))
occluded1 = types.ExternalFunction("rtcOccluded1", types.void(types.uint64, types.uint64, types.uint64))
