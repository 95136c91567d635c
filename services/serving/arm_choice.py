"""Which arm a request's joints belong to: the model's (its robot and the kinematics it was given),
the request's own calibrated kinematics of that arm, or a refusal naming both arms when the request
is for another one. /act and /calibrations (fit, plan, check) compute the tip from the joints with
the arm chosen here; /predict moves the model's own arm (its spec's robot and kinematics), or through
a stored calibration the arm that calibration was fitted on."""

from __future__ import annotations

from services.robot.arms import DEFAULT_ROBOT, Arm, arm
from services.spec import ArmKinematics, JobSpec


class ArmRefused(ValueError):
    """The request's ``field`` (robot or kinematics) does not fit; the message says why."""

    def __init__(self, field: str, msg: str):
        super().__init__(msg)
        self.field = field


def request_arm(trained: JobSpec | None, robot: str | None, kinematics: ArmKinematics | None) -> Arm:
    """The arm of a request about a model trained on ``trained`` (None: no model), that says it is
    for ``robot`` (None: the model's, or the paper's UR10 without a model) and may carry the arm's
    own ``kinematics`` (None: the model's, else the nominal DH)."""
    name = robot or (trained.robot if trained is not None else DEFAULT_ROBOT)
    if trained is not None:
        _refuse_another_arm(trained, name)
    if kinematics is not None:
        try:
            return kinematics.arm(name)
        except ValueError as exc:
            raise ArmRefused("kinematics", str(exc)) from exc
    if trained is not None:
        return trained.arm()
    return arm(name)


def calibration_arm(trained: JobSpec, robot: str, kinematics: ArmKinematics | None) -> Arm:
    """The arm a stored calibration was fitted on (its ``robot`` with its ``kinematics``, or the
    nominal DH), whose joint goals put the tip where its ``T_base_cam`` says, for a model trained
    on ``trained``; ArmRefused naming both arms when it is another arm than the model's."""
    _refuse_another_arm(trained, robot)
    return request_arm(None, robot, kinematics)


def _refuse_another_arm(trained: JobSpec, name: str) -> None:
    if name != trained.robot:
        ours, theirs = arm(trained.robot), arm(name)
        raise ArmRefused(
            "robot",
            f"this model was trained for the {ours.label} (d = {list(ours.d_m)} m, a = {list(ours.a_m)} m); "
            f"the request is for the {theirs.label} (d = {list(theirs.d_m)} m, a = {list(theirs.a_m)} m): "
            f"its joints put the tip elsewhere; train a model with robot {name!r} (POST /jobs)",
        )
