"""Timing of the anticipation (Section V-B, Fig. 6).

All durations are seconds and convert to frames at the scene's frame rate, so 24, 30, 60 and 120 fps
give the same motion in time.

* recognition at ``impact - TTC`` (the TTC within 0.25-1.0 s, Section V-B);
* an optional startle peaking 130-180 ms after recognition (we use :data:`STARTLE_S`, 150 ms);
* the sustained pose reached "just in time", :data:`SLACK_S` before the impact;
* with no collision (a kinematic-only bake, or a miss) the pose is held about a third of a second
  (:data:`HOLD_S`), then blended back to the mocap over at least :data:`RETURN_S`, longer where the
  displacement to undo needs it (:func:`return_seconds`);
* with a collision the dynamic response follows the impact (50-100 ms of contact, :data:`CONTACT_S`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from .threat import TTC_RANGE

#: Startle peak after recognition (Section V-B: 130-180 ms, from Cooke et al.).
STARTLE_S: float = 0.150
STARTLE_RANGE_S: tuple[float, float] = (0.130, 0.180)
#: The sustained pose is complete this long before the impact ("just in time", with slack).
SLACK_S: float = 1.0 / 30.0
#: Hold of the sustained pose when nothing collides (Section V-B: "about a third of a second").
HOLD_S: float = 1.0 / 3.0
#: Blend back to the mocap after the hold: at least this long, ...
RETURN_S: float = 0.30
#: ... long enough that the ease back adds no more than these speeds to the mocap's own (a bone's turn,
#: deg/s; the pelvis's travel, m/s): half of the quality bound's 1000 deg/s, the rest left to the mocap's
#: own motion; its 0.5 m/s allowance over the capture's pelvis ...
RETURN_TURN_DEG_S: float = 500.0
RETURN_TRAVEL_M_S: float = 0.5
#: ... and at most this long (s).
RETURN_MAX_S: float = 1.0
#: Burst of pure physics after contact (Section V-B: 50-100 ms), for the dynamic response.
CONTACT_S: float = 0.075


class TimingError(ValueError):
    """The clip cannot hold the anticipation (e.g. the impact is too close to its start)."""


@dataclass
class Timing:
    """Scene frames (fractional) of each phase of one threat's anticipation (Fig. 6)."""

    recognize: float
    startle: float | None
    sustain: float
    impact: float
    hold_end: float
    ret: float
    fps: float
    end: float | None = None    # the clip's last frame, when the return (or the hold) runs past it

    def as_dict(self) -> dict[str, float | None]:
        """The phases' frames (and ``end``, only when the clip ends before the return)."""
        return {k: v for k, v in asdict(self).items() if k != "end" or v is not None}

    @property
    def window(self) -> tuple[int, int]:
        """First and last whole frames the synthesis writes: recognition to the first whole frame at or after
        the return, which is back on the mocap; or to the clip's last frame, when it ends before that."""
        last = int(np.ceil(self.ret - 1e-9))
        if self.end is not None:
            last = min(last, int(np.floor(self.end + 1e-6)))
        return int(np.ceil(self.recognize - 1e-9)), last


def timing(impact_frame: float, fps: float, ttc: float, startle: bool = True,
           first_frame: float | None = None, last_frame: float | None = None,
           startle_s: float = STARTLE_S, slack_s: float = SLACK_S, hold_s: float = HOLD_S,
           return_s: float = RETURN_S) -> Timing:
    """The frames of every phase (Section V-B); TimingError when the clip is too short for them.

    ``first_frame``/``last_frame`` bound the clip: the recognition must not come before its start (the
    message says how much time there is).  A clip that ends before the return (or the hold) does keeps
    its phases' times: the result ends there, part of the way back, rather than squeezing the return
    into the frames left (a blend of a few frames whips; our choice, issue 11).
    """
    if not fps > 0:
        raise TimingError(f"the frame rate must be positive, not {fps}")
    ttc = float(np.clip(ttc, *TTC_RANGE))
    if not STARTLE_RANGE_S[0] <= startle_s <= STARTLE_RANGE_S[1]:
        raise TimingError(f"the startle must peak 130-180 ms after recognition, not "
                          f"{startle_s * 1000:.0f} ms")
    rec = impact_frame - ttc * fps
    # A hundredth of a frame short is rounding (a BVH's 0.008333 s reads as 120.0048 fps), not a lack of time.
    if first_frame is not None and rec < first_frame - 0.01:
        have = (impact_frame - first_frame) / fps
        needed = ttc * fps - (impact_frame - first_frame)
        raise TimingError(f"the impact at frame {impact_frame:g} leaves only {have:.3f} s after the clip's "
                          f"start (frame {first_frame:g}) but the recognition time (TTC) is {ttc:.3f} s: "
                          f"move the impact at least {needed:.2f} frames later or shorten the TTC")
    sustain = impact_frame - slack_s * fps
    st = rec + startle_s * fps if startle else None
    if st is not None and st >= sustain:
        st = None  # no room for a startle before the sustained pose
    hold_end = impact_frame + hold_s * fps
    ret = hold_end + return_s * fps
    return Timing(recognize=rec, startle=st, sustain=sustain, impact=float(impact_frame), hold_end=hold_end,
                  ret=ret, fps=float(fps), end=_clip_end(ret, last_frame))


def return_seconds(turn_deg: float, travel_m: float) -> float:
    """How long the return (Section V-B: "blended back to the original motion capture") takes to undo a
    displacement of ``turn_deg`` (the largest turn of a bone between the held pose and the mocap) and
    ``travel_m`` (the pelvis's distance from the mocap's): the ease (:func:`ease`) over ``T`` peaks at
    ``1.5 / T`` of its distance a second, so ``T = 1.5 max(turn / RETURN_TURN_DEG_S, travel /
    RETURN_TRAVEL_M_S)``, within :data:`RETURN_S`..:data:`RETURN_MAX_S`."""
    need = 1.5 * max(turn_deg / RETURN_TURN_DEG_S, travel_m / RETURN_TRAVEL_M_S, 0.0)
    return float(np.clip(need, RETURN_S, RETURN_MAX_S))


def with_return(t: Timing, return_s: float, last_frame: float | None = None) -> Timing:
    """``t`` with a return of ``return_s`` seconds after its hold (the window ending at the clip's
    ``last_frame`` if the return runs past it, as :func:`timing` does)."""
    ret = t.hold_end + return_s * t.fps
    return replace(t, ret=ret, end=_clip_end(ret, last_frame if last_frame is not None else t.end))


def _clip_end(ret: float, last_frame: float | None) -> float | None:
    """:attr:`Timing.end`: the clip's last frame when the return ``ret`` runs past it, else None."""
    return float(last_frame) if last_frame is not None and ret > last_frame + 1e-6 else None


def ease(t: np.ndarray) -> np.ndarray:
    """Ease-in / ease-out weight on [0, 1] (smoothstep ``3t^2 - 2t^3``): zero slope at both ends."""
    t = np.clip(np.asarray(t, float), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def startle_key(recognize: float, startle: float, fps: float) -> float:
    """The whole frame the startle pose is keyed on (Section V-B): the one nearest the startle peak
    ``startle`` whose time after ``recognize`` stays within 130-180 ms (the nearest whole frame when no
    whole frame is in that range, at very low frame rates)."""
    lo = recognize + STARTLE_RANGE_S[0] * fps
    hi = recognize + STARTLE_RANGE_S[1] * fps
    f = float(np.clip(round(startle), np.ceil(lo - 1e-9), np.floor(hi + 1e-9)))
    return f if lo - 1e-9 <= f <= hi + 1e-9 else float(round(startle))
