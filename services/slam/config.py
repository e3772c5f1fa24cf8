"""SLAM settings ([services.slam] of the car config, through config_section.load_section); every field has a
working default."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from services.common.errors import InputError
from services.runtime.carconfig import CarConfig
from services.runtime.config_section import load_section

SECTION = "services.slam"


class SlamError(InputError):
    """Bad SLAM input or settings (a key, a file, a message that cannot be used)."""


@dataclass(frozen=True, slots=True)
class SlamConfig:
    # detections
    max_range_m: float = 25.0             # detections beyond are ignored
    # relative-motion noise (see core.odometry_noise): floors per keyframe and growth with the motion
    odom_floor_m: float = 0.005
    odom_floor_rad: float = 0.001
    odom_sigma_per_m: float = 0.02        # translation sigma per metre driven (slip, scale bias)
    odom_rad_per_rad: float = 0.02        # heading sigma per radian turned
    odom_rad_per_m: float = 0.001         # heading sigma per metre driven (yaw-rate bias)
    first_pose_floor_m: float = 0.01      # floors of the prior on the first pose (from the state covariance)
    first_pose_floor_rad: float = 0.002
    abs_prior_every: int = 0              # every n-th keyframe gets the state's absolute pose as a prior (0: off;
                                          # 5 with an RTK receiver: deploy/car.toml)
    abs_prior_inflation: float = 3.0      # sigma factor on the state covariance (its errors are time-correlated)
    keyframe_min_m: float = 0.05          # a scan is a keyframe unless the car moved less than this ...
    keyframe_min_rad: float = 0.01        # ... and turned less than this (standstill)
    # association
    gate_chi2: float = 11.8               # 2 dof, 99.7 %
    gate_floor_m: float = 0.10            # added pose sigma for gating (prediction error since the last solve)
    gate_floor_rad: float = 0.01
    huber_k: float = 1.345
    # iSAM2
    relinearize_threshold: float = 0.02   # relinearise variables whose update exceeds this
    relinearize_skip: int = 10            # check for relinearisation every n-th update
    # landmarks
    confirm_sightings: int = 3            # a tentative landmark enters the graph after this many sightings ...
    tentative_window_scans: int = 8       # ... without a gap longer than this; otherwise it is pruned
    min_sightings: int = 4                # landmarks seen fewer times are left out of the frozen map
    merge_m: float = 0.3                  # landmarks closer than this are merged when the map is frozen
    # loop closure and freezing
    loop_min_travel_m: float = 60.0       # driven distance before a return to the start counts as a loop
    loop_radius_m: float = 20.0           # "back at the start": predicted pose this close to the first keyframe
    loop_old_scans: int = 100             # landmarks not seen for this many scans are "old" (from before)
    loop_search_m: float = 3.0            # largest drift the map matcher looks for
    loop_min_inliers: int = 5
    freeze_after_laps: int = 1            # map frozen after this many loop closures (0: map forever)
    freeze_margin_m: float = 15.0         # keep mapping this far past the closure so the start area settles
    freeze_iterations: int = 5
    # localisation
    loc_iterations: int = 3
    # output
    map_publish_every: int = 10           # scans between ConeMap messages
    # states kept behind the newest: a scan older than that is rejected no_state, so this is how far the cones may
    # lag the estimator (a LiDAR behind on a loaded machine; the estimator without output delay runs ahead)
    state_buffer_s: float = 10.0
    # a state this much older than the newest is a new time line (the estimator restarted or reset after a time
    # jump, a new replay, or the newest was a bad stamp): the buffer starts again from it (state_timeline_reset)
    state_jump_s: float = 2.0
    # time alignment (services/runtime/align.py): a scan waits for the state that covers its stamp
    align_max_wait_s: float = 1.0         # ... at most this long (scan time); then rejected wait_expired
    align_max_queue: int = 32             # ... with at most this many scans waiting
    map_file: str = ""                    # a saved map: localise against it from the start

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int | float) and not isinstance(v, bool) and v < 0:
                raise ValueError(f"{f.name} must not be negative, got {v}")

    @classmethod
    def from_config(cls, config: CarConfig) -> SlamConfig:
        """[services.slam]: unknown keys, wrong types and negative numbers are ConfigErrors naming the key."""
        return load_section(config, SECTION, cls)
