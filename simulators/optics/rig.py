"""The simulated inspection head: two mono cameras, a laser line projector, and how they sit on the flange.

Head frame ``head``: origin at the laser's emitter, z along the central laser ray (towards the part), x along
the projected line (across the seam), y along the seam. The laser plane is the head's x-z plane, so with the
head's y along the seam the plane is perpendicular to the seam. Both cameras look at the point
``(0, 0, stand_off)`` from either side of the laser plane (displaced along y), with their image x along the
head's x: the stripe runs across the image and the epipolar lines run down it (they cross at about 90 deg).

The true calibration follows from this spec exactly: ``Rig.stereo`` (OpenCV convention X_r = R X_l + T) and
``Rig.cam2tcp`` (tcp = flange, zero TCP, DESIGN.md 5).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from station.calibration.files import HandEyeCalibration, StereoCalibration, read_yaml_mapping
from station.errors import ConfigError, ErrorCode, FileFieldError
from station.geometry import FloatArray, PinholeCamera, StereoRig, compose, invert, make_transform


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraSpec(_Model):
    """One camera: lens, sensor and its small deviations from the nominal mounting."""

    focal_mm: float = Field(default=16.0, gt=0)
    pixel_pitch_um: float = Field(default=4.8, gt=0)
    image_size: tuple[int, int] = (1280, 1024)
    aspect: float = Field(default=1.0005, gt=0, description="fy / fx")
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    dist: tuple[float, float, float, float, float] = (-0.11, 0.14, 2e-4, -1.5e-4, -0.04)
    f_number: float = Field(default=5.6, gt=0)
    focus_distance_mm: float = Field(default=200.0, gt=0)
    mount_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    full_well_e: float = Field(default=10500.0, gt=0)
    read_noise_e: float = Field(default=9.0, ge=0)
    black_level_dn: float = Field(default=3.0, ge=0)
    prnu: float = Field(default=0.01, ge=0, description="pixel response non-uniformity, relative")
    dsnu_dn: float = Field(default=0.4, ge=0, description="dark signal non-uniformity, DN rms")
    psf_sigma_px: float = Field(default=0.55, ge=0, description="lens + pixel PSF, Gaussian sigma in px")
    noise_seed: int = 0

    @property
    def focal_px(self) -> float:
        return self.focal_mm / (self.pixel_pitch_um * 1e-3)

    def camera(self) -> PinholeCamera:
        w, h = self.image_size
        f = self.focal_px
        k = np.array(
            [
                [f, 0.0, (w - 1) / 2 + self.principal_offset_px[0]],
                [0.0, f * self.aspect, (h - 1) / 2 + self.principal_offset_px[1]],
                [0.0, 0.0, 1.0],
            ]
        )
        return PinholeCamera(k, np.asarray(self.dist), (w, h))


class LaserSpec(_Model):
    """Laser line projector at the head origin, fanning in the head's x-z plane."""

    wavelength_nm: float = Field(default=660.0, gt=0)
    fan_angle_deg: float = Field(default=30.0, gt=0, lt=170)
    sheet_waist_mm: float = Field(default=0.09, gt=0, description="1/e^2 half-thickness at the sheet focus")
    sheet_focus_mm: float = Field(default=200.0, gt=0)
    rayleigh_mm: float = Field(default=35.0, gt=0)
    line_falloff: float = Field(default=0.25, ge=0, lt=1, description="relative power drop at the fan ends")


class GeometrySpec(_Model):
    stand_off_mm: float = Field(default=200.0, gt=0, description="laser emitter to the nominal surface point")
    camera_distance_mm: float = Field(
        default=200.0, gt=0, description="camera centre to the nominal surface point"
    )
    camera_tilt_deg: float = Field(
        default=18.0, gt=0, lt=60, description="each camera's angle from the laser plane"
    )


class RigSpec(_Model):
    """Everything that defines the simulated head (the file configs/sim-cell/rig.yaml)."""

    left: CameraSpec = CameraSpec(
        principal_offset_px=(4.3, -3.1), mount_error_deg=(0.0, 0.0, 0.0), noise_seed=11
    )
    right: CameraSpec = CameraSpec(
        focal_mm=16.02,
        principal_offset_px=(-2.7, 5.2),
        dist=(-0.104, 0.128, -1.2e-4, 2.1e-4, -0.03),
        mount_error_deg=(0.25, -0.4, 0.3),
        noise_seed=23,
    )
    laser: LaserSpec = LaserSpec()
    geometry: GeometrySpec = GeometrySpec()
    head2tcp_translation_mm: tuple[float, float, float] = (42.0, -6.5, 96.0)
    head2tcp_rotvec_rad: tuple[float, float, float] = (0.004, -0.006, 1.5708)


def _camera2head(spec: CameraSpec, geometry: GeometrySpec, side: str) -> FloatArray:
    """Camera frame -> head frame for the nominal convergent geometry plus the camera's mount error."""
    a = math.radians(geometry.camera_tilt_deg)
    sign = -1.0 if side == "left" else 1.0  # left camera on the head's -y side
    target = np.array([0.0, 0.0, geometry.stand_off_mm])
    z = np.array([0.0, -sign * math.sin(a), math.cos(a)])
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    centre = target - geometry.camera_distance_mm * z
    nominal = np.eye(4)
    nominal[:3, 0], nominal[:3, 1], nominal[:3, 2], nominal[:3, 3] = x, y, z, centre
    err = make_transform(np.radians(np.asarray(spec.mount_error_deg)), [0.0, 0.0, 0.0])
    return compose(nominal, err)


@dataclass(frozen=True)
class Rig:
    """The built head: cameras, their poses, the laser, and the true calibration files' content."""

    spec: RigSpec
    left: PinholeCamera
    right: PinholeCamera
    cam2head: FloatArray  # left camera
    cam_r2head: FloatArray
    head2tcp: FloatArray

    @functools.cached_property
    def _fixed_transforms(self) -> dict[str, FloatArray]:
        """The rig's fixed transforms, computed once: the renderer asks for them dozens of times a pair.
        Read-only; the properties hand out copies."""
        out = {
            "laser2cam": invert(self.cam2head),
            "cam2cam_r": compose(invert(self.cam_r2head), self.cam2head),
        }
        for m in out.values():
            m.setflags(write=False)
        return out

    @property
    def laser2cam(self) -> FloatArray:
        """Laser (= head) frame -> left camera frame."""
        return self._fixed_transforms["laser2cam"].copy()

    @property
    def cam2cam_r(self) -> FloatArray:
        return self._fixed_transforms["cam2cam_r"].copy()

    @property
    def cam2tcp(self) -> FloatArray:
        return compose(self.head2tcp, self.cam2head)

    @property
    def stereo_rig(self) -> StereoRig:
        m = self.cam2cam_r
        return StereoRig(self.left, self.right, m[:3, :3], m[:3, 3])

    @property
    def stereo(self) -> StereoCalibration:
        return StereoCalibration(
            rig=self.stereo_rig,
            rms_px=0.0,
            provenance={
                "created": TRUTH_CREATED,
                "source": "simulators.optics (true rig of the simulated cell)",
            },
        )

    @property
    def hand_eye(self) -> HandEyeCalibration:
        return HandEyeCalibration(
            cam2tcp=self.cam2tcp,
            method="truth",
            residuals={"rotation_deg": 0.0, "translation_mm": 0.0},
            provenance={
                "created": TRUTH_CREATED,
                "source": "simulators.optics (true cam2tcp of the simulated cell)",
            },
        )

    def camera_spec(self, side: str) -> CameraSpec:
        return self.spec.left if side == "left" else self.spec.right

    def mm_per_px_at(self, distance_mm: float) -> float:
        return distance_mm / self.spec.left.focal_px


def build_rig(spec: RigSpec | None = None) -> Rig:
    s = spec or RigSpec()
    head2tcp = make_transform(np.asarray(s.head2tcp_rotvec_rad), np.asarray(s.head2tcp_translation_mm))
    return Rig(
        spec=s,
        left=s.left.camera(),
        right=s.right.camera(),
        cam2head=_camera2head(s.left, s.geometry, "left"),
        cam_r2head=_camera2head(s.right, s.geometry, "right"),
        head2tcp=head2tcp,
    )


@functools.lru_cache(maxsize=1)
def default_rig() -> Rig:
    return build_rig(RigSpec())


def load_rig_spec(path: str | Path) -> RigSpec:
    """Read a rig spec YAML (a ``rig:`` mapping, or the spec at the top level); errors name the field.

    ``rig: other.yaml`` (as in configs/sim-cell/world.yaml) follows the reference, relative to the file.
    """
    p = Path(path)
    doc = read_yaml_mapping(p, code=ErrorCode.CONFIG)
    body: Any = doc.get("rig", doc)
    if isinstance(body, str):
        return load_rig_spec(p.parent / body)
    if not isinstance(body, dict):
        raise FileFieldError(str(p), "rig", "a mapping or a path to a rig YAML", code=ErrorCode.CONFIG)
    body = {k: v for k, v in body.items() if k not in ("provenance", "note")}
    try:
        return RigSpec.model_validate(body)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise FileFieldError(str(p), where, err["msg"], code=ErrorCode.CONFIG) from exc


def write_cell_files(out_dir: str | Path, spec: RigSpec | None = None) -> dict[str, Path]:
    """Write rig.yaml (the spec), stereo.yaml (true stereo) and hand_eye.yaml (true cam2tcp) into out_dir."""
    import yaml

    from station.calibration.files import save_hand_eye, save_stereo

    rig = build_rig(spec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig_doc = {
        "note": "Simulated inspection head (simulators.optics). Regenerate with "
        "`python -m simulators.optics write-config --out configs/sim-cell`.",
        "rig": rig.spec.model_dump(mode="json"),
    }
    rig_path = out / "rig.yaml"
    rig_path.write_text(yaml.safe_dump(rig_doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    stereo_path = save_stereo(out / "stereo.yaml", _fixed_provenance_stereo(rig))
    he = rig.hand_eye
    hand_eye_path = save_hand_eye(out / "hand_eye.yaml", he)
    return {"rig": rig_path, "stereo": stereo_path, "hand_eye": hand_eye_path}


def _fixed_provenance_stereo(rig: Rig) -> StereoCalibration:
    st = rig.stereo
    return StereoCalibration(rig=st.rig, rms_px=0.0, provenance=dict(st.provenance), extra={})


# A fixed "created" keeps the generated files byte-identical from run to run (they are committed).
TRUTH_CREATED = "simulator truth (deterministic)"


def spec_from_any(config: object) -> RigSpec:
    """Accept None, a RigSpec, a Rig, or a path to a rig YAML."""
    if config is None:
        return RigSpec()
    if isinstance(config, RigSpec):
        return config
    if isinstance(config, Rig):
        return config.spec
    if isinstance(config, str | Path):
        return load_rig_spec(config)
    raise ConfigError(f"cannot build a rig from {type(config).__name__}")
