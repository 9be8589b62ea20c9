"""The Earth Studio route: the footage route's frames at the poses and intrinsics of a Google Earth
Studio camera export (earth_studio.py), so no mapping and no scale to fix: points are triangulated at
the fixed poses (sfm.run_sfm_fixed_poses) and the model is in ENU metres at the export's origin.
The export's track points become seeds of the city; the seeds file's own seeds are checks."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...config import to_dict
from ...fileio import sha256_file
from ...geo.geodesy import ecef_to_enu
from . import FixedAlignment
from .footage import FootageRoute

if TYPE_CHECKING:
    from ...executors import Execution
    from ..build_city import BuildCityConfig, BuildSources
    from ..frames import FrameSet

EARTH_STUDIO_STEPS = 20
"""frames of the default trajectory between the first two track points"""


class EarthStudioFootageRoute(FootageRoute):
    name = "earth-studio footage"

    def __init__(self, sources: BuildSources, config: BuildCityConfig):
        from ..earth_studio import load_export

        super().__init__(sources, config)
        self.path = Path(sources.earth_studio)
        self.export = load_export(self.path, sources.origin)
        self.origin = self.export.enu_origin()
        self.default_name = self.path.stem.replace(".", "_")

    def inputs(self) -> dict[str, str | None]:
        return {"earth_studio": sha256_file(self.path), **super().inputs()}

    def provenance(self) -> dict[str, Any]:
        return {
            "earth_studio": {
                "file": str(self.path.resolve()),
                "kind": self.export.kind,
                "frames": self.export.num_frames + 1,
            }
        }

    def fixed_frame(self) -> FixedAlignment:
        landmarks = {n: ecef_to_enu(p[None], self.origin)[0] for n, p in self.export.track_points.items()}
        return FixedAlignment(
            f"earth-studio ({self.export.kind} export: poses and intrinsics fixed)",
            self.origin,
            landmarks,
            EARTH_STUDIO_STEPS,
        )

    def _sfm_identity(self, frame_set: FrameSet) -> dict[str, Any]:
        return super()._sfm_identity(frame_set) | {
            "earth_studio": sha256_file(self.path),
            "origin": to_dict(self.origin),
        }

    def _sfm(
        self,
        frame_set: FrameSet,
        sfm_dir: Path,
        lines: list[str],
        execution: Execution,
        image_hashes: dict[str, str],
    ) -> None:
        """Points triangulated at the export's poses (no chunks, so the frames' hashes are not
        needed here; the matching runs in batches on `execution`'s workers)."""
        from ..sfm import run_sfm_fixed_poses

        times = [f.time_s for f in frame_set.frames] if frame_set.footage == "video" else None
        index = self.export.frame_for(frame_set.names, times, f"{frame_set.footage} {frame_set.image_dir}")
        cameras = self.export.cameras(self.origin)
        by_name = {n: cameras[i] for n, i in zip(frame_set.names, index, strict=True)}
        result = run_sfm_fixed_poses(
            frame_set.image_dir,
            frame_set.names,
            sfm_dir,
            frame_set.footage,
            self.config.sfm,
            by_name,
            execution,
        )
        fys = sorted({c.intrinsics.fy for c in by_name.values()})
        lens = f"fy {fys[0]:.1f} px" if len(fys) == 1 else f"a zoom: fy {fys[0]:.1f}-{fys[-1]:.1f} px"
        lines.append(
            f"sfm: {result.registered}/{result.total} frames at the Earth Studio export's poses "
            f"({self.export.kind} export, {lens}), {result.points} points "
            f"triangulated, reprojection error {result.mean_reprojection_error_px:.2f} px "
            f"({', '.join(f'{k} {v:.1f} s' for k, v in result.seconds.items())})"
        )

    def _pose_warnings(self, rec, views) -> list[str]:
        return []  # the export's focal length is known
