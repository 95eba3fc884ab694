"""Vision for closing the loop through two unsynchronised cameras (paper section VI).

- :mod:`.camera`: :class:`CameraModel` (intrinsics, distortion, world-to-camera pose, JSON
  files per camera id) and the default rig :func:`two_orthogonal_cameras`.
- :mod:`.grid`: :class:`CircleGrid`, the calibration board's asymmetric circle grid.
- :mod:`.render`: :func:`render_frame`, rendered frames that replace the cameras in simulation.
- :mod:`.sources`: frame sources chosen by a ``type`` field (:func:`make_source`: ``device``
  or ``rendered``).
- :mod:`.detect`: :class:`MarkerDetector`, HSV tip-marker detection with explicit statuses.
- :mod:`.calibrate`: grid detection, intrinsics, start-up extrinsics (behind
  ``ctr calibrate``).
- :mod:`.triangulate`: two-view triangulation and :class:`UnsynchronisedTriangulator`.
- :mod:`.backbone`: backbone point clouds from clicked pairs or from frames.

Imports point down: camera and grid import no other vision module; render imports them;
sources and calibrate import render; detect, triangulate and backbone sit beside them.

World frame everywhere: origin at the robot's entry point, z along insertion, metres.
"""

from ctr_common.vision.backbone import (
    BackboneFileError,
    backbone_from_images,
    backbone_from_pairs,
    backbone_from_points_file,
    base_frame_from_backbone,
    load_point_pairs,
    save_point_pairs,
)
from ctr_common.vision.calibrate import (
    CalibrationError,
    ExtrinsicsResult,
    IntrinsicsResult,
    average_rotations,
    calibrate_extrinsics,
    calibrate_intrinsics,
    detect_grid,
    grid_pose_in_camera,
)
from ctr_common.vision.camera import (
    CameraFileError,
    CameraModel,
    Pose,
    camera_from_info,
    default_grid_pose,
    load_camera,
    save_camera,
    two_orthogonal_cameras,
)
from ctr_common.vision.detect import (
    DetectionStatus,
    DetectorConfig,
    HsvRange,
    MarkerDetection,
    MarkerDetector,
)
from ctr_common.vision.grid import CircleGrid
from ctr_common.vision.render import example_robot, render_frame, render_solution
from ctr_common.vision.sources import (
    SOURCE_TYPES,
    DeviceSource,
    Frame,
    FrameSource,
    RenderedSource,
    SourceConfigError,
    StaleFrameError,
    make_source,
)
from ctr_common.vision.triangulate import (
    TipEstimate,
    TipStatus,
    Triangulation,
    TriangulationStatus,
    UnsynchronisedTriangulator,
    triangulate,
    triangulate_points,
)

__all__ = [
    "SOURCE_TYPES",
    "BackboneFileError",
    "CalibrationError",
    "CameraFileError",
    "CameraModel",
    "CircleGrid",
    "DetectionStatus",
    "DetectorConfig",
    "DeviceSource",
    "ExtrinsicsResult",
    "Frame",
    "FrameSource",
    "HsvRange",
    "IntrinsicsResult",
    "MarkerDetection",
    "MarkerDetector",
    "Pose",
    "RenderedSource",
    "SourceConfigError",
    "StaleFrameError",
    "TipEstimate",
    "TipStatus",
    "Triangulation",
    "TriangulationStatus",
    "UnsynchronisedTriangulator",
    "average_rotations",
    "backbone_from_images",
    "backbone_from_pairs",
    "backbone_from_points_file",
    "base_frame_from_backbone",
    "calibrate_extrinsics",
    "calibrate_intrinsics",
    "camera_from_info",
    "default_grid_pose",
    "detect_grid",
    "example_robot",
    "grid_pose_in_camera",
    "load_camera",
    "load_point_pairs",
    "make_source",
    "render_frame",
    "render_solution",
    "save_camera",
    "save_point_pairs",
    "triangulate",
    "triangulate_points",
    "two_orthogonal_cameras",
]
