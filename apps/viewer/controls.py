"""The viewer's state that a person changes: the descriptor being asked for and the view toggles,
with the keyboard's meaning. The panel, the keyboard and the drivers all write here; the session
reads it once per frame.

Keys are named by plain strings ("left", "space", "f12", "3") so the window's key codes and the
tests meet in one table, :data:`KEY_HELP`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from walknet.descriptor import AROUSAL_RANGE, Descriptor, LabelTable

# The paper's Figure 1: valence (columns, low to high) x arousal (rows, low to high), with the
# corpus style of each zone (../shared/data/README.md); high valence / low arousal has no take.
ZONES = {
    (1, 1): "sad", (2, 1): "tired", (3, 1): "calm",
    (1, 2): "not confident", (2, 2): "normal", (3, 2): "proud",
    (1, 3): "angry", (2, 3): "active", (3, 3): "happy",
}
STEER_STEP = 0.25
AROUSAL_STEP = 0.25

KEY_HELP = {
    "left / right": f"steer: direction -/+ {STEER_STEP}",
    "up / down": f"arousal +/- {AROUSAL_STEP}",
    "0": "walk straight (direction 0)",
    "1-9": "affect zone (1 sad ... 9 happy, laid out like a keypad)",
    "space": "pause",
    "r": "reset",
    "g / t / p": "ghost / trail / physics on-off",
    "f": "foot lock on-off (the kinematic root follows the planted foot)",
    "f9": "record mp4 on/off",
    "f12": "screenshot",
}


def zone_of_key(key: str) -> tuple[int, int] | None:
    """(valence, arousal) of number key "1".."9": keypad layout, 1 bottom-left = low/low."""
    if len(key) == 1 and key in "123456789":
        k = int(key) - 1
        return 1 + k % 3, 1 + k // 3
    return None


def rebalance(weights: dict[str, float], names: list[str], name: str, value: float) -> dict[str, float]:
    """Weights over ``names`` that sum to 1 with ``name`` set to ``value`` (clipped to [0, 1]); the
    others keep their proportions, or share the rest equally when they were all zero."""
    if name not in names:
        raise ValueError(f"unknown weight {name!r}; known are {names}")
    value = min(max(float(value), 0.0), 1.0)
    others = [n for n in names if n != name]
    rest = 1.0 - value
    total = sum(max(weights.get(n, 0.0), 0.0) for n in others)
    out = {name: value}
    for n in others:
        if total > 1e-12:
            out[n] = rest * max(weights.get(n, 0.0), 0.0) / total
        else:
            out[n] = rest / len(others) if others else 0.0
    if not others:
        out[name] = 1.0
    return out


@dataclass
class Controls:
    """What the person asks for. ``descriptor`` is kept valid (clamped) after every change.

    The one-shot requests (``reset``, ``screenshot``) are set by the panel or a key and cleared by
    the loop that acts on them.
    """

    table: LabelTable = field(default_factory=LabelTable.default)
    descriptor: Descriptor = field(default_factory=Descriptor)
    physics: bool = True
    assist: bool = True
    # Track with the balance controller (physics/balance.py: joint torques only, no assist);
    # takes precedence over ``assist``.
    balance: bool = False
    ghost: bool = True
    trail: bool = True
    paused: bool = False
    recording: bool = False
    follow_path: bool = False
    foot_lock: bool = False
    reset: bool = False
    screenshot: bool = False

    def __post_init__(self):
        self.descriptor = self.descriptor.validated(self.table, clamp=True)

    @property
    def tracking(self) -> str:
        """The physics tracking mode asked for: "balance", "assist" or "pd"."""
        return "balance" if self.balance else "assist" if self.assist else "pd"

    def update(self, **values) -> None:
        """Set descriptor fields (direction, valence, arousal, signature, function), clamped."""
        d = self.descriptor.to_dict()
        d.update(values)
        self.descriptor = Descriptor.from_dict(d).validated(self.table, clamp=True)

    def set_zone(self, valence: float, arousal: float) -> None:
        self.update(valence=valence, arousal=arousal)

    def steer(self, delta: float) -> None:
        self.update(direction=self.descriptor.direction + delta)

    def set_signature(self, name: str, value: float) -> None:
        self.update(signature=rebalance(self.descriptor.signature, self.table.signatures, name, value))

    def set_function(self, name: str, value: float) -> None:
        self.update(function=rebalance(self.descriptor.function, self.table.functions, name, value))

    def weight(self, kind: str, name: str) -> float:
        return float(getattr(self.descriptor, kind).get(name, 0.0))

    def zone(self) -> tuple[int, int]:
        """The nearest of the nine zones to the current valence and arousal."""
        def near(v):
            return int(min(max(round(v), 1), 3))
        return near(self.descriptor.valence), near(self.descriptor.arousal)

    def handle_key(self, key: str) -> bool:
        """Apply a key press; returns whether the key means anything here."""
        key = key.lower()
        if key in ("left", "right"):
            self.steer(STEER_STEP if key == "right" else -STEER_STEP)
        elif key in ("up", "down"):
            a = self.descriptor.arousal + (AROUSAL_STEP if key == "up" else -AROUSAL_STEP)
            self.update(arousal=min(max(a, AROUSAL_RANGE[0]), AROUSAL_RANGE[1]))
        elif key == "0":
            self.update(direction=0.0)
        elif zone_of_key(key):
            self.set_zone(*zone_of_key(key))
        elif key == "space":
            self.paused = not self.paused
        elif key == "r":
            self.reset = True
        elif key == "g":
            self.ghost = not self.ghost
        elif key == "t":
            self.trail = not self.trail
        elif key == "p":
            self.physics = not self.physics
        elif key == "f":
            self.foot_lock = not self.foot_lock
        elif key == "f9":
            self.recording = not self.recording
        elif key == "f12":
            self.screenshot = True
        else:
            return False
        return True

