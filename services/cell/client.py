"""A small HTTP client of the handeye-rl API: the calls a robot cell makes.

    client = HandEyeClient("http://127.0.0.1:8000", api_key=os.environ.get("HANDEYE_API_KEY"))
    model = client.model(model_id)                       # home_joints_rad, spec, target box, ...
    answer = client.act(model_id, target_cam_m, tip_cam_m, joints_rad, prev_action)
    calibration = client.calibrate(samples, model_id=model_id)
    goals = client.predict_transform(model_id, target_cam_m, calibration["id"])

Every failure is one :class:`ServiceError` whose message says which call failed and why, in the
service's own words: a 422's fields, a 401's key rule, a 404's missing id, a 503's retry delay, or
the URL that could not be reached. Vectors are checked before they are sent (NaN is not JSON).

A 429 or 503 is asked again after its ``Retry-After``, and a connection error after a back-off,
within a bound (:class:`~services.cell.retries.RetryPolicy`: 5 attempts, 120 s of waiting); each
retry is one line to ``on_retry`` (default: a logging warning), e.g. ``POST /models/m/act: service
busy (429): retrying in 2 s, attempt 2 of 5``. Which calls may be sent again on which errors:
:mod:`services.cell.retries`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np
from numpy.typing import ArrayLike

from services.cell.retries import NEVER_SENT, RETRIED_STATUSES, RetryPolicy, retry_after_s

DEFAULT_TIMEOUT_S = 30.0
log = logging.getLogger("handeye.client")
DEFAULT_RETRY = RetryPolicy()


class ServiceError(RuntimeError):
    """A call to the service failed. ``status`` is the HTTP status (None: no answer at all);
    ``fields`` the ``(field, msg)`` pairs of a 422."""

    def __init__(self, message: str, status: int | None = None, fields: Sequence[tuple[str, str]] = ()):
        super().__init__(message)
        self.status = status
        self.fields = list(fields)

    @classmethod
    def from_response(cls, response: httpx.Response) -> ServiceError:
        """The error an answer of status >= 400 stands for, with the service's message."""
        request = response.request
        where = f"{request.method} {request.url.path}"
        try:
            body = response.json()
        except ValueError:
            body = None
        detail = body.get("detail") if isinstance(body, dict) else None
        fields: list[tuple[str, str]] = []
        if isinstance(detail, list):  # a 422: every offending field with its message
            fields = [
                (str(d.get("field", ".".join(map(str, d.get("loc", ()))))), str(d.get("msg", "")))
                for d in detail
                if isinstance(d, dict)
            ]
            text = body.get("message") or "; ".join(f"{f}: {m}" for f, m in fields)
        elif detail is not None:
            text = str(detail)
        else:
            text = response.text.strip()[:300] or response.reason_phrase
        if response.status_code == 404 and text == "Not Found":  # no route at all, not a missing id
            text += " (this service has no such endpoint: is it an older version?)"
        if response.status_code == 401:
            text += " (give the client the service's key: --api-key or HANDEYE_API_KEY)"
        retry_after = response.headers.get("Retry-After")
        if response.status_code in (429, 503) and retry_after:
            text += f" (retry after {retry_after} s)"
        return cls(f"{where}: HTTP {response.status_code}: {text}", response.status_code, fields)


@dataclass(frozen=True)
class Sample:
    """One settled pose for a calibration: the tip as the camera saw it (camera frame, m) and the
    controller's joints at that instant (rad)."""

    tip_cam_m: np.ndarray
    joints_rad: np.ndarray
    # The sighting's covariance (3x3, camera frame, mm^2); the service weighs the fit by them when
    # every sample has one, and refuses a calibration where only some do.
    tip_cov_cam_mm2: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {
            "tip_cam_m": _vector("tip_cam_m", self.tip_cam_m, 3),
            "joints_rad": _vector("joints_rad", self.joints_rad, 6),
        }
        if self.tip_cov_cam_mm2 is not None:
            body["tip_cov_cam_mm2"] = _matrix3("tip_cov_cam_mm2", self.tip_cov_cam_mm2)
        return body


class HandEyeClient:
    """The API at ``base_url``. ``api_key`` goes in ``X-API-Key`` on every call (the service asks
    for it on the calls that write). ``http`` replaces the connection (e.g. FastAPI's TestClient,
    which is an ``httpx.Client``); the client then uses that one's base URL. ``kinematics`` (the
    JSON form of the arm's own kinematics, services/robot/arm_calibration.read_kinematics_file)
    goes with every act, calibration, plan and check: the tips then come from the arm's chain.
    ``retry`` bounds the retries (module docstring); ``sleep`` and ``wall_clock_s`` (the time
    an HTTP-date Retry-After is counted from) are the system's unless a test gives its own;
    ``on_retry`` gets each retry's line."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        http: httpx.Client | None = None,
        kinematics: dict[str, Any] | None = None,
        retry: RetryPolicy = DEFAULT_RETRY,
        sleep: Callable[[float], None] = time.sleep,
        wall_clock_s: Callable[[], float] = time.time,
        on_retry: Callable[[str], None] = log.warning,
    ):
        self._owns_http = http is None
        if http is None:
            http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s)
        self._http = http
        self.base_url = str(self._http.base_url).rstrip("/")
        self.timeout_s = timeout_s
        self._headers = {"X-API-Key": api_key} if api_key else {}
        self._arm = {} if kinematics is None else {"kinematics": kinematics}
        self.retry = retry
        self._sleep = sleep
        self._wall_clock_s = wall_clock_s
        self._on_retry = on_retry
        self._answered = False  # has the service answered this client yet?

    def with_kinematics(self, kinematics: dict[str, Any] | None) -> HandEyeClient:
        """This client (the same connection, which the original still owns) sending ``kinematics``
        with every act, calibration, plan and check."""
        other = copy.copy(self)
        other._owns_http = False
        other._arm = {} if kinematics is None else {"kinematics": kinematics}
        return other

    def with_retry_notices(self, on_retry: Callable[[str], None]) -> HandEyeClient:
        """This client (the same connection, which the original still owns) telling ``on_retry``
        of every retry (a session's progress stream)."""
        other = copy.copy(self)
        other._owns_http = False
        other._on_retry = on_retry
        return other

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> HandEyeClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- the calls --------------------------------------------------------------------------------

    def model(self, model_id: str) -> dict[str, Any]:
        """``GET /models/{id}``: the model record (``home_joints_rad``, ``spec``, ``target_box_base_m``,
        ``tool_offset_m``, ``camera_pose_base``, ...)."""
        return self._request("GET", f"/models/{_path(model_id)}")

    def act(
        self,
        model_id: str,
        target_cam_m: ArrayLike,
        tip_cam_m: ArrayLike,
        joints_rad: ArrayLike,
        prev_action: ArrayLike | None = None,
        tool_offset_m: ArrayLike | None = None,
        camera_noise_mm: float | None = None,
        target_cov_cam_mm2: ArrayLike | None = None,
        tip_cov_cam_mm2: ArrayLike | None = None,
        calibration_id: str | None = None,
    ) -> dict[str, Any]:
        """``POST /models/{id}/act``: the next move for what the cell measured at rest now.

        ``prev_action`` is the previous answer's ``action`` in this episode (None at its first
        step); ``camera_noise_mm`` the camera's noise per axis, which the service allows for when
        it decides ``done``; ``target_cov_cam_mm2`` / ``tip_cov_cam_mm2`` a point's noise as a 3x3
        covariance (camera frame, mm^2) instead, for a camera whose depth is noisier than its image;
        ``calibration_id`` a stored calibration of this camera, through which the service also
        judges the tip by the arm's joints (``tip_judged_by``). The answer holds
        ``joint_goals_rad`` (for movej), ``action``, ``done``, ``seen_distance_m``,
        ``tip_goal_base_m``, ``step_m``, ``noise_warning``, ...
        """
        body: dict[str, Any] = {
            "target_cam_m": _vector("target_cam_m", target_cam_m, 3),
            "tip_cam_m": _vector("tip_cam_m", tip_cam_m, 3),
            "joints_rad": _vector("joints_rad", joints_rad, 6),
            "prev_action": None if prev_action is None else _vector("prev_action", prev_action),
        }
        if tool_offset_m is not None:
            body["tool_offset_m"] = _vector("tool_offset_m", tool_offset_m, 3)
        if camera_noise_mm is not None:
            body["camera_noise_mm"] = _number("camera_noise_mm", camera_noise_mm)
        if target_cov_cam_mm2 is not None:
            body["target_cov_cam_mm2"] = _matrix3("target_cov_cam_mm2", target_cov_cam_mm2)
        if tip_cov_cam_mm2 is not None:
            body["tip_cov_cam_mm2"] = _matrix3("tip_cov_cam_mm2", tip_cov_cam_mm2)
        if calibration_id is not None:
            body["calibration_id"] = calibration_id
        return self._request("POST", f"/models/{_path(model_id)}/act", json=body | self._arm, stateless=True)

    def calibrate(
        self,
        samples: Sequence[Sample],
        model_id: str | None = None,
        tool_offset_m: ArrayLike | None = None,
    ) -> dict[str, Any]:
        """``POST /calibrations``: ``T_base_cam`` fitted to the samples, stored; the answer has its
        ``id``, ``T_base_cam``, ``residual_rms_mm``, ``n_inliers``, the sigmas, ..."""
        body: dict[str, Any] = {"samples": [s.to_json() for s in samples]}
        if model_id is not None:
            body["model_id"] = model_id
        if tool_offset_m is not None:
            body["tool_offset_m"] = _vector("tool_offset_m", tool_offset_m, 3)
        return self._request("POST", "/calibrations", json=body | self._arm)

    def calibration(self, calibration_id: str) -> dict[str, Any]:
        """``GET /calibrations/{id}``: a stored calibration, its samples included."""
        return self._request("GET", f"/calibrations/{_path(calibration_id)}")

    def plan(
        self,
        model_id: str,
        samples: Sequence[Sample],
        camera_noise_mm: float | None,
        sigma_deg: float,
        sigma_mm: float,
        unseen_joints_rad: Sequence[ArrayLike] = (),
    ) -> dict[str, Any]:
        """``POST /calibrations/plan``: the next pose (``next.joints_rad``), ``phase``,
        ``goal_met`` and the sigmas now and after it, for the samples so far; the poses of
        ``unseen_joints_rad`` (the camera did not see the tool there) left out."""
        body: dict[str, Any] = {
            "model_id": model_id,
            "samples": [s.to_json() for s in samples],
            "goal": {"rotation_sigma_deg": _number("sigma_deg", sigma_deg),
                     "translation_sigma_mm": _number("sigma_mm", sigma_mm)},
        }  # fmt: skip
        if camera_noise_mm is not None:
            body["camera_noise_mm"] = _number("camera_noise_mm", camera_noise_mm)
        if unseen_joints_rad:
            body["unseen_joints_rad"] = [_vector("unseen_joints_rad", q, 6) for q in unseen_joints_rad]
        return self._request("POST", "/calibrations/plan", json=body | self._arm, stateless=True)

    def check(
        self, calibration_id: str, samples: Sequence[Sample], camera_noise_mm: float | None = None
    ) -> dict[str, Any]:
        """``POST /calibrations/{id}/check``: whether the camera moved since (``moved``, the
        statistic, and by how much)."""
        body: dict[str, Any] = {"samples": [s.to_json() for s in samples]}
        if camera_noise_mm is not None:
            body["camera_noise_mm"] = _number("camera_noise_mm", camera_noise_mm)
        path = f"/calibrations/{_path(calibration_id)}/check"
        return self._request("POST", path, json=body | self._arm, stateless=True)

    def check_calibration_access(self) -> None:
        """Fail now, not after a whole session, if ``POST /calibrations`` would refuse this client.

        Posts a body without samples: the service checks the key before it reads a body, so a
        missing or wrong key is a 401 (raised here) and a good one a 422 for the missing samples
        (expected: nothing is stored). A service without the endpoint answers 404 (raised)."""
        try:
            self._request("POST", "/calibrations", json={})
        except ServiceError as exc:
            if exc.status != 422:
                raise
            return
        raise ServiceError(
            "POST /calibrations accepted a body without samples; refusing to go on, since "
            "it may have stored an empty calibration"
        )

    def predict_transform(
        self, model_id: str, target_cam_m: ArrayLike, calibration_id: str
    ) -> dict[str, Any]:
        """``GET /predict?mode=transform``: joint goals (from home, by IK) for a camera-seen target
        mapped to the base frame through the stored calibration ``calibration_id``."""
        target = ",".join(repr(v) for v in _vector("target_cam_m", target_cam_m, 3))
        return self._request(
            "GET",
            "/predict",
            params={
                "model_id": model_id,
                "target": target,
                "mode": "transform",
                "calibration_id": calibration_id,
            },
        )

    # -- plumbing ---------------------------------------------------------------------------------

    def _request(self, method: str, path: str, stateless: bool = False, **kwargs: Any) -> dict[str, Any]:
        """One call, retried within :attr:`retry` (module docstring); ``stateless``: a POST that
        stores nothing, sent again after any transport error (a GET always is)."""
        resend = stateless or method == "GET"
        waited_s = 0.0
        attempts, attempt = self.retry.attempts, 0
        while True:
            attempt += 1
            try:
                response = self._http.request(method, path, headers=self._headers, **kwargs)
            except httpx.TransportError as exc:
                if not self._answered:  # a wrong URL, or a service not started: waiting mends neither
                    raise self._unreachable(method, path, exc) from exc
                if not (resend or isinstance(exc, NEVER_SENT)):
                    lost = self._unreachable(method, path, exc)
                    raise ServiceError(
                        f"{lost}; not sent again, since the service may have done it before the "
                        "connection failed (GET /calibrations lists what it stored)"
                    ) from exc
                delay_s: float | None = self.retry.backoff_s * 2 ** (attempt - 1)
                error = self._unreachable(method, path, exc)
                cause: BaseException | None = exc
                why = f"service unreachable ({type(exc).__name__})"
            else:
                self._answered = True
                if response.status_code not in RETRIED_STATUSES:
                    return _answer(response, method, path)
                delay_s = retry_after_s(response.headers.get("Retry-After"), self._wall_clock_s())
                error, cause = ServiceError.from_response(response), None
                why = f"service busy ({response.status_code})"
            if delay_s is None:  # the service did not say when: it is not for the client to guess
                raise error
            if attempt == attempts or waited_s + delay_s > self.retry.max_wait_s:
                raise _given_up(error, attempt, waited_s, delay_s, self.retry) from cause
            self._on_retry(
                f"{method} {path}: {why}: retrying in {delay_s:g} s, attempt {attempt + 1} of {attempts}"
            )
            self._sleep(delay_s)
            waited_s += delay_s

    def _unreachable(self, method: str, path: str, exc: httpx.TransportError) -> ServiceError:
        """The error of a call that got no answer: the service's silence, or no connection."""
        if isinstance(exc, httpx.TimeoutException):
            return ServiceError(
                f"{method} {path}: the handeye service at {self.base_url} did not answer "
                f"within {self.timeout_s:g} s ({type(exc).__name__})"
            )
        return ServiceError(  # connection refused, DNS, reset
            f"{method} {path}: cannot reach the handeye service at {self.base_url}: "
            f"{exc or type(exc).__name__}"
        )


def _answer(response: httpx.Response, method: str, path: str) -> dict[str, Any]:
    if response.status_code >= 400:
        raise ServiceError.from_response(response)
    try:
        return response.json()
    except ValueError as exc:
        raise ServiceError(
            f"{method} {path}: HTTP {response.status_code} with a body that is not "
            f"JSON: {response.text[:200]!r}",
            response.status_code,
        ) from exc


def _given_up(
    error: ServiceError, attempt: int, waited_s: float, delay_s: float, retry: RetryPolicy
) -> ServiceError:
    """``error`` as the call's last word, saying why it was not tried again (a client that
    makes one attempt says nothing more than the service did)."""
    if retry.attempts == 1:
        return error
    if attempt == retry.attempts:
        why = f"gave up after {attempt} attempts and {waited_s:g} s of waiting"
    else:
        why = (
            f"not retried: {delay_s:g} s more would pass this client's bound of {retry.max_wait_s:g} s waited"
        )
    return ServiceError(f"{error}; {why}", error.status, error.fields)


def _path(segment: str) -> str:
    """An id as one path segment: a stray '/' or '?' cannot reach another endpoint."""
    return quote(str(segment), safe="")


def _vector(name: str, values: ArrayLike, n: int | None = None) -> list[float]:
    v = [float(x) for x in np.asarray(values, dtype=float).ravel()]
    if n is not None and len(v) != n:
        raise ValueError(f"{name} must have {n} numbers, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _matrix3(name: str, values: ArrayLike) -> list[list[float]]:
    """A 3x3 matrix as rows; the service checks that it is a covariance (symmetric, PSD)."""
    shape = np.shape(values)
    if shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {shape}")
    return [_vector(f"{name}[{i}]", row, 3) for i, row in enumerate(np.asarray(values, dtype=float))]


def _number(name: str, value: float) -> float:
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value}")
    return x
