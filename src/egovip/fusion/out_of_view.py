"""Arms the cameras would have seen: negative evidence from the field of view (egovip addition).

The orientation network (paper 4.5) places an arm the detector does not report from the wrist
IMU and the window's past. Where the arm has left the view upward (an arm raise, a wave, a
punch), the estimated upper arm is often too low (docs/orient_net.md: 15-25 degrees on the
validation clip ``slash_normal`` and on ``punch``), and so the elbow and wrist land just
inside the edge of the fisheye images. There the cameras would have seen them: near the edge
of a downward view nothing of the body stands between the camera and the arm, which is why
the undetected arm joints of the validation and comparison captures that the estimate puts
within 20 degrees of the edge are all outside the view in truth or missed by the detector,
none hidden (docs/pipeline.md); the hidden ones lie 20 to 40 degrees inside it (a few) and
mostly deeper. The band, 30 degrees, was chosen on three validation sets.

So :class:`ArmOutOfView`, each frame after the body fit, for each arm whose elbow and wrist
were both left undetected (``BodyState.observed``):

1. The margin of each of the two joints in each camera: ``half_fov - angle from the optical
   axis`` (degrees) where the joint is in the field of view (``FisheyeCamera.in_fov``).
2. If a joint is in a field of view and every such joint's margin is below
   ``edge_band_deg``, the upper arm turns about the shoulder by the smallest multiple of
   ``step_deg`` (at most ``max_turn_deg``) that takes both joints out of both fields of view.
   The turn raises the arm: its axis is ``u x z`` (``u`` the upper arm, ``z`` up), so the
   elbow moves up in the vertical plane through the upper arm. The forearm keeps its IMU
   rotation and moves with the elbow.
3. Where no such turn exists, or the upper arm is vertical, the arm is left as it was.

``ours`` only (``ReconstructorConfig.out_of_view``); the result is not fed back to the next
frame's multi-view step. Frames are those of docs/conventions.md: world z up,
``T_world_cam = T_world_head @ camera.T_head_cam``, ``p_cam = R^T (p_world - o)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egovip import geometry as geo
from egovip import skeleton as sk
from egovip.errors import InputError

#: (shoulder, elbow, wrist) joint indices and the upper-arm limb bone of each arm (l, r).
_ARMS = tuple((sk.J[f"{s}_shoulder"], sk.J[f"{s}_elbow"], sk.J[f"{s}_wrist"],
               sk.LIMB_BONES.index(f"{s}_upper_arm")) for s in "lr")
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class OutOfViewConfig:
    """:class:`ArmOutOfView`'s settings (egovip addition; docs/pipeline.md)."""

    edge_band_deg: float = 30.0
    """An undetected arm joint estimated in a field of view less than this far (degrees from
    its edge) is taken to be outside it (0: off). Chosen on three validation sets
    (docs/pipeline.md)."""
    max_turn_deg: float = 60.0
    """Largest turn of the upper arm."""
    step_deg: float = 1.0
    """Resolution of the turn."""

    def __post_init__(self) -> None:
        for name, lo in (("edge_band_deg", 0.0), ("max_turn_deg", 0.0), ("step_deg", 0.0)):
            v = getattr(self, name)
            zero_ok = name == "edge_band_deg"
            ok = (not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
                  and (v >= lo if zero_ok else v > lo))
            if not ok:
                raise InputError(f"OutOfViewConfig.{name}", "must be a finite number "
                                 f"{'>=' if zero_ok else '>'} 0, got {v!r}")
        if self.step_deg > self.max_turn_deg:
            raise InputError("OutOfViewConfig.step_deg", f"must not exceed max_turn_deg "
                             f"({self.max_turn_deg}), got {self.step_deg!r}")

    @property
    def enabled(self) -> bool:
        return self.edge_band_deg > 0


class ArmOutOfView:
    """Moves undetected arms estimated at the edge of the cameras' view out of it
    (:class:`OutOfViewConfig`). Stateless between frames; ``turn_deg`` (2,) is the last
    frame's turn of each arm (0: not moved)."""

    def __init__(self, config: OutOfViewConfig, cameras: Sequence) -> None:
        self.config = config
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise InputError("ArmOutOfView", "needs at least one camera")
        self._phis = np.radians(np.arange(config.step_deg, config.max_turn_deg + 1e-9,
                                          config.step_deg))
        # Where a camera's whole half-angle circle projects into its image (the default rig's
        # fisheyes: the circle touches the image edges), in_fov is the angle test alone and
        # the projection is skipped (a disc star-shaped about the principal point whose rim
        # lies in the convex image lies in it).
        az = np.linspace(0.0, 2.0 * np.pi, 361)
        self._angle_only = []
        for cam in self.cameras:
            th = cam.half_fov - 1e-9
            rim = np.stack([np.sin(th) * np.cos(az), np.sin(th) * np.sin(az),
                            np.full_like(az, np.cos(th))], axis=-1)
            self._angle_only.append(bool(cam.in_image(cam.project(rim)).all()))
        self.reset()

    def reset(self) -> None:
        self.turn_deg = np.zeros(2)

    def in_view(self, T_world_cams: list[np.ndarray], P: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """For points P (N, 3): in any field of view (N,) and the largest margin
        ``half_fov - angle`` in degrees over the cameras whose view holds the point (-inf
        where none does). ``FisheyeCamera.in_fov``, with the projection (the image bounds)
        computed only for the points within the half angle, and not at all for a camera
        whose half-angle circle lies in its image."""
        inside = np.zeros(len(P), bool)
        margin = np.full(len(P), -np.inf)
        for cam, T, angle_only in zip(self.cameras, T_world_cams, self._angle_only, strict=True):
            p_cam = (P - T[:3, 3]) @ T[:3, :3]
            ang = cam.angle_from_axis(p_cam)
            ins = ang <= cam.half_fov + 1e-12
            if ins.any() and not angle_only:
                k = np.flatnonzero(ins)
                ins[k] = cam.in_image(cam.project(p_cam[k]))
            margin = np.where(ins, np.maximum(margin, np.degrees(cam.half_fov - ang)), margin)
            inside |= ins
        return inside, margin

    def step(self, state, T_world_head: np.ndarray) -> None:
        """Turn, in place, the upper arms of ``state`` (an ``egovip.fusion.BodyState``) whose
        undetected elbow and wrist lie at the edge of a camera's view. ``T_world_head`` (4, 4)
        is this frame's headset pose."""
        self.turn_deg = np.zeros(2)
        if not self.config.enabled:
            return
        J = state.joints_world
        T_head = np.asarray(T_world_head, float)
        if T_head.shape != (4, 4) or not np.isfinite(T_head).all():
            return
        arms = [i for i, (s, e, w, _) in enumerate(_ARMS) if not (
            state.observed[e] or state.observed[w]) and np.isfinite(J[[s, e, w]]).all()]
        if not arms:
            return
        Ts = [T_head @ np.asarray(c.T_head_cam, float) for c in self.cameras]
        idx = [j for i in arms for j in _ARMS[i][1:3]]  # elbow, wrist of each candidate arm
        inside_all, margin_all = self.in_view(Ts, J[idx])
        for k, i in enumerate(arms):
            s, e, w, ua = _ARMS[i]
            inside, margin = inside_all[2 * k:2 * k + 2], margin_all[2 * k:2 * k + 2]
            if not inside.any() or margin[inside].max() >= self.config.edge_band_deg:
                continue
            u, f = J[e] - J[s], J[w] - J[e]
            axis = np.cross(u, _UP)
            n = float(np.linalg.norm(axis))
            if n < 1e-6 * max(float(np.linalg.norm(u)), 1e-9):
                continue  # a vertical upper arm: no raising direction
            R = geo.axis_angle(np.broadcast_to(axis / n, (len(self._phis), 3)), self._phis)
            elbows = J[s] + R @ u
            wrists = elbows + f
            ins, _ = self.in_view(Ts, np.concatenate([elbows, wrists]))
            out = np.flatnonzero(~ins[:len(R)] & ~ins[len(R):])
            if out.size == 0:
                continue
            k = int(out[0])
            J[e], J[w] = elbows[k], wrists[k]
            state.bone_rot[ua] = R[k] @ state.bone_rot[ua]
            state.bone_rot_all[sk.LIMB_BONE_IDX[ua]] = state.bone_rot[ua]
            self.turn_deg[i] = math.degrees(self._phis[k])


__all__ = ["ArmOutOfView", "OutOfViewConfig"]
