"""Device interfaces (Stage, Camera) and the real backends.

The abstract interfaces live in :mod:`drivers.stage` and :mod:`drivers.camera`; the real
backends are :mod:`drivers.pi_c867` (PI C-867 via pipython) and
:mod:`drivers.nikon` (Nikon D7100 via python-gphoto2). Nothing here imports the
simulators.
"""

from drivers.camera import Camera, CameraIdentity, CameraSettings, Frame
from drivers.errors import (
    CameraBusyError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraStorageFullError,
    CameraTimeoutError,
    CameraUnsupportedError,
    DeviceError,
    MotionError,
    NotReferencedError,
    ServoOffError,
    SoftLimitError,
    SpeedLimitError,
    StageConnectionError,
    StageError,
    StageTimeoutError,
)
from drivers.stage import MotionLogic, Stage, StageIdentity, StageLimits

__all__ = [
    "Camera",
    "CameraBusyError",
    "CameraConfigError",
    "CameraDisconnectedError",
    "CameraError",
    "CameraIdentity",
    "CameraSettings",
    "CameraStorageFullError",
    "CameraTimeoutError",
    "CameraUnsupportedError",
    "DeviceError",
    "Frame",
    "MotionError",
    "MotionLogic",
    "NotReferencedError",
    "ServoOffError",
    "SoftLimitError",
    "SpeedLimitError",
    "Stage",
    "StageConnectionError",
    "StageError",
    "StageIdentity",
    "StageLimits",
    "StageTimeoutError",
]
