"""File-creation properties for run files that h5py does not wrap.

Why: in HDF5's earliest file format a group keeps its links in a B-tree of symbol-table
nodes (8 links per node by default) with the names in a local heap (256 bytes by
default), and a chunked dataset finds its chunks through a B-tree of 64 chunks per node.
When one of these fills up, HDF5 allocates a new node at the end of the file and rewrites
the existing parent in place. If the writer is killed during that flush, the parent can
point past the end recorded in the superblock, and committed objects reached through it
(an earlier avalanche, the events log) can no longer be opened. This was seen in the kill
tests after about 30 avalanches in one run.

The cure is to size these structures up front so that they never split during a run:
``H5Pset_sym_k`` (links per symbol-table node), ``H5Pset_istore_k`` (chunks per index node)
and ``H5Pset_local_heap_size_hint`` (root group name heap). h5py exposes none of them, so
they are set with ``ctypes`` on the very HDF5 library h5py loaded (found in
``/proc/self/maps``, or in h5py's bundled library folder), on a file-creation property list
h5py created, and read back to prove that the library instance is the same one. If any
step fails the defaults are used and the reason is returned, for the run file to record.
"""

from __future__ import annotations

import ctypes
import functools
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
from h5py import h5p

SYM_LEAF_K = 64
"""Half the links per symbol-table node: 128 links before a group's first split, so the
root holds 125 avalanches (plus protocol, provenance, events) without restructuring."""
SYM_INTERNAL_K = 16
"""Half the children of an internal group B-tree node (HDF5's default)."""
ISTORE_K = 128
"""Half the chunks per chunk-index node: 256 chunks before a dataset's index splits."""
ROOT_HEAP_BYTES = 8192
"""Room for the root group's link names (16 bytes per avalanche name): 500 avalanches."""

_LIB_NAME = re.compile(r"libhdf5(-[0-9a-f]+)?\.(so|dylib)")


def _candidates() -> Iterator[str]:
    seen: set[str] = set()
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                path = line.split()[-1] if line.strip() else ""
                if _LIB_NAME.search(os.path.basename(path)) and path not in seen:
                    seen.add(path)
                    yield path
    except OSError:
        pass
    root = Path(h5py.__file__).parent
    for folder in (root.parent / "h5py.libs", root / ".dylibs"):
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                if _LIB_NAME.search(p.name) and str(p) not in seen:
                    seen.add(str(p))
                    yield str(p)


def _bind(lib: Any) -> None:
    hid = ctypes.c_int64
    uint = ctypes.c_uint
    lib.H5Pset_sym_k.argtypes = [hid, uint, uint]
    lib.H5Pget_sym_k.argtypes = [hid, ctypes.POINTER(uint), ctypes.POINTER(uint)]
    lib.H5Pset_istore_k.argtypes = [hid, uint]
    lib.H5Pget_istore_k.argtypes = [hid, ctypes.POINTER(uint)]
    lib.H5Pset_local_heap_size_hint.argtypes = [hid, ctypes.c_size_t]
    lib.H5Pget_local_heap_size_hint.argtypes = [hid, ctypes.POINTER(ctypes.c_size_t)]
    for name in (
        "H5Pset_sym_k",
        "H5Pget_sym_k",
        "H5Pset_istore_k",
        "H5Pget_istore_k",
        "H5Pset_local_heap_size_hint",
        "H5Pget_local_heap_size_hint",
    ):
        getattr(lib, name).restype = ctypes.c_int


def _apply(lib: Any, plist_id: int) -> bool:
    if lib.H5Pset_sym_k(plist_id, SYM_INTERNAL_K, SYM_LEAF_K) < 0:
        return False
    if lib.H5Pset_istore_k(plist_id, ISTORE_K) < 0:
        return False
    if lib.H5Pset_local_heap_size_hint(plist_id, ROOT_HEAP_BYTES) < 0:
        return False
    ik, lk, istore = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
    heap = ctypes.c_size_t()
    ok = (
        lib.H5Pget_sym_k(plist_id, ctypes.byref(ik), ctypes.byref(lk)) >= 0
        and lib.H5Pget_istore_k(plist_id, ctypes.byref(istore)) >= 0
        and lib.H5Pget_local_heap_size_hint(plist_id, ctypes.byref(heap)) >= 0
    )
    return ok and (ik.value, lk.value, istore.value, heap.value) == (
        SYM_INTERNAL_K,
        SYM_LEAF_K,
        ISTORE_K,
        ROOT_HEAP_BYTES,
    )


@functools.cache
def _library() -> Any | None:
    """h5py's own HDF5 library, proven by setting and reading back the sizes on a property
    list h5py created (a different library instance would not know its id)."""
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            _bind(lib)
        except (OSError, AttributeError):
            continue
        probe = h5p.create(h5p.FILE_CREATE)  # kept alive: its id must stay open
        if _apply(lib, int(probe.id)):
            return lib
    return None


def sized_fcpl() -> tuple[Any, str]:
    """A file-creation property list with the sizes above, and ``""``; or, if they cannot
    be set, a default one and the reason."""
    fcpl = h5p.create(h5p.FILE_CREATE)
    lib = _library()
    if lib is None:
        return fcpl, "HDF5 structure sizes could not be set (HDF5 library not found)"
    if not _apply(lib, int(fcpl.id)):
        return h5p.create(h5p.FILE_CREATE), "HDF5 refused the structure sizes"
    return fcpl, ""


def file_sizes(f: Any) -> tuple[int, int] | None:
    """``(sym_leaf_k, istore_k)`` an open h5py file was created with (the heap hint is not
    kept in the file), or ``None`` if the library cannot be asked."""
    lib = _library()
    if lib is None:
        return None
    plist = f.id.get_create_plist()
    ik, lk, istore = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
    pid = int(plist.id)
    lib.H5Pget_sym_k(pid, ctypes.byref(ik), ctypes.byref(lk))
    lib.H5Pget_istore_k(pid, ctypes.byref(istore))
    return lk.value, istore.value


def tuning_text() -> str:
    """What :func:`sized_fcpl` sets, for the run file's ``@hdf5_structure`` attribute."""
    return (
        f"sym_k={SYM_INTERNAL_K},{SYM_LEAF_K} istore_k={ISTORE_K} root_local_heap={ROOT_HEAP_BYTES}"
    )
