"""The verification stage's settings (`configs/verify/*.yaml`), validated like every config."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ualpr.configfile import read_yaml, shipped_config, validate


class VerifyOptions(BaseModel):
    """How a loop-closure candidate is checked against its query (docs/localization.md).

    The defaults are those of `configs/verify/default.yaml`, the one configuration the committed
    verified results use; every field is in metres, degrees or counts."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    level: bool = Field(True, description="level each scan with gravity where it is known")
    min_range_m: float = Field(0.5, ge=0)
    max_range_m: float = Field(40.0, gt=0)
    max_points: int = Field(20000, ge=100, description="a denser scan is thinned evenly")
    max_fine_points: int = Field(1500, ge=100, description="voxels kept at fine_voxel_m")
    max_coarse_points: int = Field(750, ge=100, description="voxels kept at coarse_voxel_m")
    bev_cell_m: float = Field(0.5, gt=0)
    bev_size: int = Field(96, ge=16, le=1024, description="cells per side of the BEV image")
    bev_ground_clear_m: float = Field(1.2, ge=0, description="BEV: points this far above the "
                                      "scan's ground level")
    bev_max_points: int = Field(6000, ge=100)
    bev_whiten: float = Field(0.5, ge=0, le=1, description="phase correlation: the cross "
                              "spectrum over |.|**whiten")
    yaw_span_deg: float = Field(45.0, ge=0, le=180)
    yaw_step_deg: float = Field(5.0, gt=0, le=90)
    max_shift_m: float = Field(12.0, gt=0)
    coarse_voxel_m: float = Field(1.0, gt=0)
    coarse_corr_m: float = Field(2.0, gt=0)
    coarse_iters: int = Field(10, ge=0, le=1000)
    fine_voxel_m: float = Field(0.5, gt=0)
    fine_corr_m: float = Field(1.0, gt=0)
    fine_iters: int = Field(15, ge=1, le=1000)
    neighbors: int = Field(10, ge=3, le=100, description="points per covariance")
    overlap_m: float = Field(0.5, gt=0)
    overlap_points: int = Field(400, ge=10)
    neighbours_of_top: int = Field(3, ge=0, description="candidates whose time neighbours are "
                                   "verified too")
    neighbour_span: int = Field(2, ge=0, description="scans either side of such a candidate")

    @model_validator(mode="after")
    def _ranges(self) -> VerifyOptions:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        if self.fine_voxel_m > self.coarse_voxel_m:
            raise ValueError("fine_voxel_m must not exceed coarse_voxel_m")
        if self.bev_size % 2:
            raise ValueError("bev_size must be even")
        return self


def load_verify_options(value: str | Path = "default") -> VerifyOptions:
    """A shipped verification config by name (`default`) or the path of a YAML file."""
    path = shipped_config(value, "verify")
    return validate(VerifyOptions, read_yaml(path, "verification config"), str(path))
