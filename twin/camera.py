"""The rig's camera above the backend: frames, the lab's marker reading, and the valve angle from it.

Both backends hand the episode a `FrameSource` (`Backend.camera()`): the twin renders its
`rig_camera` (twin.sim.camera), the rig reads its USB camera or the virtual rig's served frames
(hardware.camera). Everything from a frame on is this module's, the same for both:

- `MarkerDetector`, the lab's method (cares_lib vision/ArucoDetector.py and MarkerDetector.py;
  docs/sources.md, "The rig's camera"): ArUco `detectMarkers` with DICT_4X4_50, the marker's pose
  from its four corners, then Rodrigues -> the lab's `rotation_to_euler` -> degrees mod 360. The
  lab called `cv2.aruco.estimatePoseSingleMarkers`; OpenCV 4.7 removed it from the Python
  bindings (5.0 has none), and its documented replacement is `cv2.solvePnP` on the same four
  corners of the same square, here with SOLVEPNP_IPPE_SQUARE, the solver OpenCV made for it.
- `CameraValveSensor`: the valve angle from the marker's yaw. A camera looking down the valve axis
  sees the valve's counter-clockwise turn as a clockwise yaw, so valve = offset - yaw (mod 360);
  the offset is the image's x axis direction (models/gripper_params.toml [camera] image_x_angle),
  which the lab calibrated against its encoder (MagnetObject.offset). Up to
  `DETECTION_ATTEMPTS` frames are tried (the lab's `detection_attempts`, 5 in
  `observed_object_state`); none with the marker is a `MarkerNotFound`, a typed reading failure
  (the lab returned -1 or zeros), which the episode treats as every failed reading: the step ends
  its episode flagged, and its transitions stay out of the replay buffer (twin.episode).
- `LensModel`: the lab's distortion put on a pinhole picture (the twin renders pinhole images).

Frames are RGB, uint8, height x width x 3, each with the time it was taken on the backend's clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np
from numpy.typing import NDArray

from twin.backend import BackendFault

ROUND_TRIP_PX = 0.05  # a lens map entry is an inverse when it distorts back to within this of its pixel
DETECTION_ATTEMPTS = 5  # frames tried per reading (gripper_gym b379990 observed_object_state: 5)
# Where the valve's angle comes from: "encoder", the XL330's (the paper's rig), or "camera", the ArUco
# marker on the valve (the lab's first rig). The env setting `valve_sensor` (twin.env_config) is typed by it.
ValveSensor = Literal["encoder", "camera"]
VALVE_SENSORS: tuple[str, ...] = get_args(ValveSensor)


class CameraFault(BackendFault):
    """The camera did not give a frame (unplugged, stopped answering, a server gone)."""

    kind = "camera"


class MarkerNotFound(BackendFault):
    """No frame of a reading showed the valve's marker: a typed reading failure, not a broken rig."""

    kind = "no-marker"


@dataclass(frozen=True)
class CameraIntrinsics:
    """OpenCV's pinhole camera: focal lengths and principal point in pixels of a width x height
    frame, distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...]

    @property
    def matrix(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> NDArray[np.float64]:
        return np.asarray(self.distortion, dtype=np.float64)

    @classmethod
    def from_params(cls, params=None) -> "CameraIntrinsics":  # params: twin.modelgen.GripperParams
        """The lab's calibration, as models/gripper_params.toml [camera] holds it."""
        from twin.modelgen.params import GripperParams

        c = (params or GripperParams.load())["camera"]
        return cls(int(c["width"]), int(c["height"]), c["fx"], c["fy"], c["cx"], c["cy"],
                   tuple(c[k] for k in ("k1", "k2", "p1", "p2", "k3")))


@dataclass(frozen=True)
class Frame:
    image: NDArray[np.uint8]  # RGB, height x width x 3
    t_s: float  # when it was taken, on the backend's clock (simulated in the twin, monotonic on the rig)


class FrameSource(Protocol):
    """A camera: its intrinsics and its frames. `read_frame` raises CameraFault when none comes."""

    intrinsics: CameraIntrinsics

    def read_frame(self) -> Frame: ...


@dataclass(frozen=True)
class MarkerPose:
    marker_id: int
    position: NDArray[np.float64]  # tvec, metres, camera frame (x right, y down, z forward)
    orientation_deg: tuple[float, float, float]  # roll, pitch, yaw in [0, 360), the lab's
    rvec: NDArray[np.float64]


def rotation_to_euler(r: NDArray[np.float64]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians: cares_lib utils.rotation_to_euler (G. Slabaugh's method),
    line for line, its gimbal-lock branches included."""

    def is_close(x: float, y: float, rtol: float = 1.0e-5, atol: float = 1.0e-8) -> bool:
        return abs(x - y) <= atol + rtol * abs(y)

    yaw = 0.0
    if is_close(r[2, 0], -1.0):
        pitch = math.pi / 2.0
        roll = math.atan2(r[0, 1], r[0, 2])
    elif is_close(r[2, 0], 1.0):
        pitch = -math.pi / 2.0
        roll = math.atan2(-r[0, 1], -r[0, 2])
    else:
        pitch = -math.asin(r[2, 0])
        cos_theta = math.cos(pitch)
        roll = math.atan2(r[2, 1] / cos_theta, r[2, 2] / cos_theta)
        yaw = math.atan2(r[1, 0] / cos_theta, r[0, 0] / cos_theta)
    return roll, pitch, yaw


class MarkerDetector:
    """The lab's ArUco reading (cares_lib ArucoDetector + MarkerDetector) on RGB frames."""

    def __init__(self, intrinsics: CameraIntrinsics, marker_size_m: float, dictionary: str = "DICT_4X4_50") -> None:
        import cv2

        self.intrinsics = intrinsics
        self.marker_size_m = float(marker_size_m)
        self._cv2 = cv2
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                                 cv2.aruco.DetectorParameters())  # the lab's: defaults
        h = self.marker_size_m / 2.0
        # estimatePoseSingleMarkers' corner order: top-left, top-right, bottom-right, bottom-left
        self._object_points = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def poses(self, image: NDArray[np.uint8]) -> dict[int, MarkerPose]:
        """Every marker in the frame, by id."""
        cv2 = self._cv2
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        corners, ids, _ = self._detector.detectMarkers(gray)
        out: dict[int, MarkerPose] = {}
        if ids is None:
            return out
        k, d = self.intrinsics.matrix, self.intrinsics.dist_coeffs
        for c, marker_id in zip(corners, ids.ravel()):
            ok, rvec, tvec = cv2.solvePnP(self._object_points, c.reshape(4, 2).astype(np.float64), k, d,
                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                continue
            r, _ = cv2.Rodrigues(rvec)
            roll, pitch, yaw = (math.degrees(a) % 360.0 for a in rotation_to_euler(r))
            out[int(marker_id)] = MarkerPose(int(marker_id), tvec.ravel(), (roll, pitch, yaw), rvec.ravel())
        return out


class CameraValveSensor:
    """The valve's angle from a camera's frames: the marker's yaw, calibrated (module docstring)."""

    def __init__(self, source: FrameSource, detector: MarkerDetector, marker_id: int, offset_deg: float = 0.0,
                 attempts: int = DETECTION_ATTEMPTS) -> None:
        self.source, self.detector = source, detector
        self.marker_id, self.offset_deg, self.attempts = int(marker_id), float(offset_deg), max(1, int(attempts))
        self.last_frame: Frame | None = None

    @classmethod
    def for_source(cls, source: FrameSource, params=None) -> "CameraValveSensor":
        """The sensor for the rig's marker and mounting (models/gripper_params.toml [marker], [camera])."""
        from twin.modelgen.params import GripperParams

        p = params or GripperParams.load()
        detector = MarkerDetector(source.intrinsics, p["marker"]["size"])
        return cls(source, detector, int(p["marker"]["id"]), math.degrees(p["camera"]["image_x_angle"]))

    def valve_deg_from_yaw(self, yaw_deg: float) -> float:
        return float((self.offset_deg - yaw_deg) % 360.0)

    def read_valve_deg(self) -> float:
        """The valve angle in [0, 360) from the first of `attempts` frames showing the marker;
        MarkerNotFound if none does (CameraFault if the camera gives no frame)."""
        for _ in range(self.attempts):
            frame = self.source.read_frame()
            self.last_frame = frame
            pose = self.detector.poses(frame.image).get(self.marker_id)
            if pose is not None:
                return self.valve_deg_from_yaw(pose.orientation_deg[2])
        raise MarkerNotFound(f"the valve's marker (ArUco DICT_4X4_50 id {self.marker_id}) was in none of "
                             f"{self.attempts} frames (too dark, hidden by a finger, out of focus?)")


class LensModel:
    """The camera's lens distortion put on a pinhole picture of the same intrinsics.

    A distorted pixel (u, v) shows what the pinhole picture has at the point OpenCV's
    `undistortPoints` maps it to; the maps are computed once, and `cv2.remap` applies them
    (bilinear). The lab's coefficients (k2 = 79, k3 = -1412) fold the radial map over near the
    frame's corners: distorted radii beyond its peak (~0.229 of the focal length, 1.9 % of the
    frame, the corners) are the image of no point, so no inverse exists there; those pixels are
    drawn black, as a lens's vignetting would (`valid` says which). Sensor noise goes on top
    (`noisy`): Gaussian, `std` 8-bit levels."""

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        import cv2

        self._cv2 = cv2
        w, h = intrinsics.width, intrinsics.height
        k, d = intrinsics.matrix, intrinsics.dist_coeffs
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
        src = cv2.undistortPoints(pts, k, d, None, None, k, criteria).reshape(-1, 1, 2)
        # Where the iteration found a true inverse, distorting its answer gives the pixel back.
        ideal = cv2.undistortPoints(src, k, None).reshape(-1, 2)
        back, _ = cv2.projectPoints(np.concatenate([ideal, np.ones((len(ideal), 1))], axis=1), np.zeros(3),
                                    np.zeros(3), k, d)
        self.valid = (np.hypot(*(back.reshape(-1, 2) - pts.reshape(-1, 2)).T) < ROUND_TRIP_PX).reshape(h, w)
        src = src.reshape(h, w, 2)
        self.map_x = np.where(self.valid, src[..., 0], -1.0).astype(np.float32)
        self.map_y = np.where(self.valid, src[..., 1], -1.0).astype(np.float32)

    def distort(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        cv2 = self._cv2
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    @staticmethod
    def noisy(image: NDArray[np.uint8], std: float, rng: np.random.Generator) -> NDArray[np.uint8]:
        if std <= 0:
            return image
        noise = rng.standard_normal(image.shape, dtype=np.float32)
        noise *= np.float32(std)  # in place: the same values as `image + noise * std`, fewer temporaries
        noise += image
        return np.clip(noise, 0, 255, out=noise).astype(np.uint8)


__all__ = [
    "CameraFault",
    "CameraIntrinsics",
    "CameraValveSensor",
    "DETECTION_ATTEMPTS",
    "Frame",
    "FrameSource",
    "LensModel",
    "MarkerDetector",
    "MarkerNotFound",
    "MarkerPose",
    "VALVE_SENSORS",
    "ValveSensor",
    "rotation_to_euler",
]
