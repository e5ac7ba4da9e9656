"""Image-formation settings: every effect that hurts real stripe systems, with its parameter and default.

All effects are on by default (a renderer kinder than reality makes accuracy figures worthless). Each field
says what it models; docs/optics-simulator.md gives one line per effect on why real systems see it.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class GlueOptics(BaseModel):
    """Optical behaviour of one glue kind at the laser wavelength."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    albedo: float = Field(ge=0, le=1)
    specular: float = Field(ge=0, le=1, description="Blinn-Phong specular weight (glossy glints)")
    shininess: float = Field(gt=0)
    fresnel: float = Field(ge=0, le=1, description="fraction mirrored onward (secondary reflections)")
    translucency: float = Field(ge=0, le=1, description="diffuse fraction scattered below the surface")
    mean_free_path_mm: float = Field(gt=0, description="subsurface scattering depth scale")


GLUE_OPTICS: dict[str, GlueOptics] = {
    "white": GlueOptics(
        albedo=0.82, specular=0.06, shininess=60, fresnel=0.05, translucency=0.35, mean_free_path_mm=0.6
    ),
    "blue": GlueOptics(
        albedo=0.30, specular=0.05, shininess=80, fresnel=0.05, translucency=0.5, mean_free_path_mm=0.8
    ),
    "black": GlueOptics(
        albedo=0.035, specular=0.05, shininess=120, fresnel=0.05, translucency=0.0, mean_free_path_mm=0.3
    ),
}


class Effects(BaseModel):
    """Switches and parameters of the image formation (defaults: everything on, realistic values)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # Laser line
    laser_peak_fullwell: float = Field(
        default=1.0,
        gt=0,
        description="stripe peak (fraction of full well) on a white Lambertian plane at stand-off",
    )
    exposure_jitter: float = Field(
        default=0.35, ge=0, description="log-normal sigma of laser power x exposure"
    )
    gaussian_stripe: bool = True  # sheet thickness and optics give a Gaussian cross-profile (else 1 px)
    defocus: bool = True  # depth-dependent blur from the lens's f-number and focus distance
    specular_glints: bool = True  # Blinn-Phong highlights on glossy glue and substrate
    secondary_reflections: bool = True  # laser mirrored off the bead flanks onto the substrate
    subsurface: bool = True  # translucent glue: broadened, deeper-looking stripe
    speckle: bool = True
    speckle_contrast: float = Field(default=0.45, ge=0, le=1, description="std/mean of the speckle intensity")
    speckle_grain_px: float = Field(default=2.2, gt=0, description="subjective speckle size at the sensor")
    # Scene light
    ambient: bool = True  # uneven ambient illumination (the paper's starting problem)
    ambient_fullwell: tuple[float, float] = (0.01, 0.22)  # range of the mean ambient level (fraction of FW)
    ambient_unevenness: float = Field(default=0.8, ge=0, description="strength of gradients and hot spots")
    texture: bool = True  # substrate texture (albedo variation, brushed metal)
    vignetting: bool = True  # cos^4 natural vignetting of the lens
    # Sensor
    shot_noise: bool = True
    read_noise: bool = True
    fixed_pattern: bool = True  # PRNU and DSNU of each sensor
    blooming: bool = True  # charge spilling from saturated pixels
    bloom_fraction: float = Field(default=0.35, ge=0, le=1)
    quantise: bool = True  # 8-bit output (always uint8; False keeps rounding off only for debugging)
    occlusion: bool = True  # per-camera visibility of the stripe (z-buffer / shadow-ray test)

    def without_noise(self) -> Effects:
        """A copy with every random effect off (for geometric tests)."""
        return self.model_copy(
            update={
                "exposure_jitter": 0.0,
                "speckle": False,
                "ambient": False,
                "texture": False,
                "shot_noise": False,
                "read_noise": False,
                "fixed_pattern": False,
            }
        )
