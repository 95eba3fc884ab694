"""Coloured tip-marker detection by HSV thresholding (the paper's method), with statuses.

Pipeline per frame: threshold a downscaled copy in HSV to find candidate blobs (cheap), pick the
largest, check for a rival of similar size (ambiguous) and for contact with the image border,
then threshold, clean (morphological opening) and label again at full resolution inside a region
of interest around it. The centroid is weighted by each pixel's chroma (max - min of B, G, R):
that weight is linear in the marker's coverage of an anti-aliased edge pixel over a grey
background and is symmetric under the ring-light shading, so it is sub-pixel and unbiased.

Pixels (u, v): u right, v down, (0, 0) the centre of the top-left pixel. A detection with a
status other than OK carries no centroid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import cv2
import numpy as np


class DetectionStatus(Enum):
    """Why a frame did or did not give a marker centroid."""

    OK = "ok"
    NO_MARKER = "no_marker"              # no blob of the marker's colour (of at least min area)
    MULTIPLE_BLOBS = "multiple_blobs"    # two marker-coloured blobs of similar size: ambiguous
    AT_EDGE = "at_edge"                  # the blob touches the image border: centroid biased
    BAD_IMAGE = "bad_image"              # not an (H, W, 3) uint8 image


@dataclass(frozen=True)
class HsvRange:
    """An HSV box in OpenCV units: hue 0..179 (wraps when ``h_min > h_max``), S and V 0..255."""

    h_min: int = 45
    h_max: int = 75
    s_min: int = 110
    s_max: int = 255
    v_min: int = 50
    v_max: int = 255

    def __post_init__(self) -> None:
        for name, lo, hi in (("h", 0, 179), ("s", 0, 255), ("v", 0, 255)):
            a, b = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (lo <= a <= hi and lo <= b <= hi):
                raise ValueError(f"HsvRange {name}_min/{name}_max must lie in {lo}..{hi}")
            if name != "h" and a > b:
                raise ValueError(f"HsvRange {name}_min > {name}_max")

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """uint8 mask (255 inside) of an HSV image."""
        if self.h_min <= self.h_max:
            return cv2.inRange(hsv, (self.h_min, self.s_min, self.v_min),
                               (self.h_max, self.s_max, self.v_max))
        a = cv2.inRange(hsv, (self.h_min, self.s_min, self.v_min), (179, self.s_max, self.v_max))
        b = cv2.inRange(hsv, (0, self.s_min, self.v_min), (self.h_max, self.s_max, self.v_max))
        return cv2.bitwise_or(a, b)


#: Ranges for the usual marker colours (OpenCV hue units).
MARKER_COLOURS: dict[str, HsvRange] = {
    "green": HsvRange(45, 75, 110, 255, 50, 255),
    "red": HsvRange(170, 8, 120, 255, 60, 255),
    "blue": HsvRange(100, 125, 120, 255, 50, 255),
    "orange": HsvRange(8, 22, 130, 255, 80, 255),
}


@dataclass(frozen=True)
class DetectorConfig:
    """Marker detector settings.

    Attributes:
        hsv: one or more HSV ranges whose union is the marker colour.
        downscale: integer factor of the coarse search image.
        min_area_px: smallest full-resolution blob area accepted as a marker, px^2.
        ambiguity_ratio: a second blob with at least this fraction of the largest one's area
            makes the frame ambiguous (MULTIPLE_BLOBS).
        edge_margin_px: a blob within this distance of the border is AT_EDGE.
        open_kernel_px: side of the opening kernel (removes specks), px; 0 disables.
        roi_margin_px: margin of the full-resolution region around the coarse blob, px.
        chroma_floor: chroma (grey levels) subtracted from each pixel's weight (noise floor).
    """

    hsv: tuple[HsvRange, ...] = (MARKER_COLOURS["green"],)
    downscale: int = 4
    min_area_px: float = 12.0
    ambiguity_ratio: float = 0.3
    edge_margin_px: int = 1
    open_kernel_px: int = 3
    roi_margin_px: int = 12
    chroma_floor: float = 12.0

    def __post_init__(self) -> None:
        if isinstance(self.hsv, HsvRange):
            object.__setattr__(self, "hsv", (self.hsv,))
        if self.downscale < 1:
            raise ValueError("downscale must be >= 1")
        if not 0 < self.ambiguity_ratio <= 1:
            raise ValueError("ambiguity_ratio must be in (0, 1]")

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>") -> DetectorConfig:
        """From a deploy-file table: ``colour`` (a name in :data:`MARKER_COLOURS`) or ``hsv``
        (a list of ``{h_min, h_max, s_min, s_max, v_min, v_max}`` tables), plus any field of
        this class. Errors name the source and the key."""
        data = dict(data)
        fields = set(cls.__dataclass_fields__) - {"hsv"}
        unknown = sorted(set(data) - fields - {"colour", "hsv"})
        if unknown:
            raise ValueError(f"{source}: unknown detector key(s) {unknown}; valid: "
                             f"{sorted(fields | {'colour', 'hsv'})}")
        if "colour" in data and "hsv" in data:
            raise ValueError(f"{source}: give either 'colour' or 'hsv', not both")
        hsv: tuple[HsvRange, ...] = cls.hsv
        if "colour" in data:
            name = data.pop("colour")
            if name not in MARKER_COLOURS:
                raise ValueError(f"{source}: 'colour' is {name!r}; valid choices: "
                                 f"{sorted(MARKER_COLOURS)}")
            hsv = (MARKER_COLOURS[name],)
        elif "hsv" in data:
            try:
                hsv = tuple(HsvRange(**r) for r in data.pop("hsv"))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{source}: key 'hsv': {exc}") from exc
        try:
            return cls(hsv=hsv, **data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from exc


@dataclass
class MarkerDetection:
    """Result of one frame.

    ``centroid_px`` (u, v) is set only when ``status`` is OK. ``area_px`` is the blob's pixel
    count at full resolution, ``confidence`` in 0..1 (roundness times distinctness), ``bbox``
    (x, y, w, h) in pixels. ``reason`` explains a non-OK status.
    """

    status: DetectionStatus
    centroid_px: np.ndarray | None = None
    area_px: float = 0.0
    confidence: float = 0.0
    bbox: tuple[int, int, int, int] | None = None
    reason: str = ""
    candidates: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is DetectionStatus.OK


class MarkerDetector:
    """HSV marker detector (stateless apart from its configuration and buffers)."""

    def __init__(self, config: DetectorConfig | None = None):
        self.config = config or DetectorConfig()
        k = self.config.open_kernel_px
        self._kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) if k > 1
                        else None)

    def _mask(self, bgr: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        ranges = self.config.hsv
        m = ranges[0].mask(hsv)
        for r in ranges[1:]:
            m = cv2.bitwise_or(m, r.mask(hsv))
        return m

    def detect(self, image: np.ndarray) -> MarkerDetection:
        """Find the marker in a BGR uint8 frame."""
        cfg = self.config
        if (not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3
                or image.dtype != np.uint8):
            return MarkerDetection(DetectionStatus.BAD_IMAGE, reason="expected (H, W, 3) uint8")
        h, w = image.shape[:2]
        f = cfg.downscale
        small = image if f == 1 else cv2.resize(image, (w // f, h // f),
                                                interpolation=cv2.INTER_NEAREST)
        m_small = self._mask(small)
        n, _, stats, _ = cv2.connectedComponentsWithStats(m_small, connectivity=8)
        if n <= 1:
            return MarkerDetection(DetectionStatus.NO_MARKER, reason="no marker-coloured pixel")
        areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
        order = np.argsort(areas)[::-1]
        min_small = max(1.0, cfg.min_area_px / (f * f) * 0.3)
        big = [int(i) + 1 for i in order if areas[i] >= min_small]
        if not big:
            return MarkerDetection(DetectionStatus.NO_MARKER, candidates=n - 1,
                                   reason=f"{n - 1} specks below the minimum area")
        # full-resolution refinement around the largest coarse blob
        x, y, bw, bh = stats[big[0], :4]
        mrg = cfg.roi_margin_px
        x0, y0 = max(0, x * f - mrg), max(0, y * f - mrg)
        x1, y1 = min(w, (x + bw) * f + f + mrg), min(h, (y + bh) * f + f + mrg)
        roi = image[y0:y1, x0:x1]
        mask = self._mask(roi)
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        nr, labels, rstats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if nr <= 1:
            return MarkerDetection(DetectionStatus.NO_MARKER, candidates=len(big),
                                   reason="blob vanished after cleanup (too small or noisy)")
        ra = rstats[1:, cv2.CC_STAT_AREA]
        lab = int(np.argmax(ra)) + 1
        area = float(ra[lab - 1])
        if area < cfg.min_area_px:
            return MarkerDetection(DetectionStatus.NO_MARKER, area_px=area, candidates=len(big),
                                   reason=f"largest blob {area:.0f} px^2 < min_area_px "
                                          f"{cfg.min_area_px:.0f}")
        bx, by, bbw, bbh = (int(v) for v in rstats[lab, :4])
        bbox = (int(bx + x0), int(by + y0), bbw, bbh)
        # rivals: other coarse blobs (scaled to full resolution) or other blobs in the ROI
        rival = 0.0
        if len(big) > 1:
            rival = float(areas[big[1] - 1]) * f * f
        if nr > 2:
            rival = max(rival, float(np.sort(ra)[-2]))
        if rival >= cfg.ambiguity_ratio * area:
            return MarkerDetection(DetectionStatus.MULTIPLE_BLOBS, area_px=area, bbox=bbox,
                                   candidates=len(big),
                                   reason=f"second blob {rival:.0f} px^2 vs largest "
                                          f"{area:.0f} px^2: ambiguous")
        em = cfg.edge_margin_px
        if (bbox[0] <= em or bbox[1] <= em or bbox[0] + bbox[2] >= w - em
                or bbox[1] + bbox[3] >= h - em):
            return MarkerDetection(DetectionStatus.AT_EDGE, area_px=area, bbox=bbox,
                                   candidates=len(big),
                                   reason="marker touches the image border")
        # chroma-weighted centroid over the blob grown by one pixel (its anti-aliased rim)
        blob = (labels == lab).astype(np.uint8)
        region = cv2.dilate(blob, np.ones((3, 3), np.uint8)).astype(bool)
        roi_i = roi.astype(np.int16)
        chroma = (roi_i.max(axis=2) - roi_i.min(axis=2)).astype(np.float32)
        wgt = np.where(region, np.maximum(chroma - cfg.chroma_floor, 0.0), 0.0)
        total = float(wgt.sum())
        if total <= 0:
            return MarkerDetection(DetectionStatus.NO_MARKER, area_px=area, bbox=bbox,
                                   reason="blob has no chroma above the floor")
        ys, xs = np.nonzero(wgt)
        ww = wgt[ys, xs]
        cu = float(np.dot(ww, xs)) / total + x0
        cv = float(np.dot(ww, ys)) / total + y0
        # confidence: roundness of the blob (eigenvalue ratio of its second moments) times
        # distinctness from the runner-up
        du, dv = xs + x0 - cu, ys + y0 - cv
        cuu, cvv, cuv = (float(np.dot(ww, du * du)) / total, float(np.dot(ww, dv * dv)) / total,
                         float(np.dot(ww, du * dv)) / total)
        tr, det = cuu + cvv, cuu * cvv - cuv * cuv
        disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
        l1, l2 = tr / 2 + disc, tr / 2 - disc
        roundness = math.sqrt(max(l2, 0.0) / l1) if l1 > 0 else 0.0
        confidence = roundness * (1.0 - rival / area)
        return MarkerDetection(DetectionStatus.OK, centroid_px=np.array([cu, cv]), area_px=area,
                               confidence=float(np.clip(confidence, 0.0, 1.0)), bbox=bbox,
                               candidates=len(big))
