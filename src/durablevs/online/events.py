"""What the online learner reports: one :class:`ChangeEvent` per change of the model."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class ChangeEvent:
    """A change of the model. ``t``: index (0-based count of ``observe`` calls) of the sample that produced it.

    kind: camera-moved | camera-changed (pose + intrinsics) | hand-camera-moved | hand-camera-changed (a hand
    camera's mount on the flange, T_cam_ee, + intrinsics) | features-moved | world-marker-moved (a marker fixed in
    the world) | tool-changed | kinematics-changed | camera-added | features-added | unexplained (alarms that no
    module explains; the model is kept). module: camera | features | kinematics | None. ``detected_at``: the
    first alarm of this episode. ``residual_*_px``: RMS pixel residual over the ``samples_used`` samples, old
    and new model.
    ``scores``: penalised cost J of every hypothesis at the decision (lower is better).
    ``pixel_std_px``: for a structural update (camera-added, features-added), the predicted pixel standard
    deviation of the new module's predictions (RMS over the configurations seen; ``online.confidence``);
    ``confident`` is False while it is above about the noise (the module is not determined by its samples yet),
    and turns True (``confident_at``: the sample) once later samples determine it.
    """

    t: int
    kind: str
    module: str | None
    cameras: list = field(default_factory=list)
    features: list = field(default_factory=list)
    detected_at: int = -1
    samples_used: int = 0
    residual_before_px: float = float("nan")
    residual_after_px: float = float("nan")
    confident: bool = True
    scores: dict = field(default_factory=dict)
    pixel_std_px: float = float("nan")
    confident_at: int = -1

    def to_dict(self) -> dict:
        return asdict(self)
