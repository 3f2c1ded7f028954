"""Import open3d lazily, making its libusb dependency loadable first.

open3d's wheels link against libusb-1.0, which a bare Debian/Ubuntu machine
does not have. The ``libusb-package`` wheel ships that library; loading it
with RTLD_GLOBAL before open3d lets the dynamic linker resolve the symbol
without any system package.
"""
from __future__ import annotations

import ctypes
import functools
from types import ModuleType


@functools.cache
def open3d() -> ModuleType:
    """Return the imported ``open3d`` module (imported once, on first use)."""
    try:
        import open3d as o3d  # noqa: F401  (system libusb present)
        return o3d
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
    try:
        import libusb_package
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise ImportError(
            "open3d needs libusb-1.0: install the 'libusb-package' wheel "
            "(pip install libusb-package) or the system package libusb-1.0-0"
        ) from exc
    path = libusb_package.get_library_path()
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    import open3d as o3d

    return o3d
