"""The model artifact: an ONNX file whose metadata says what it is. onnxruntime only.

Metadata: one JSON document under the ONNX metadata key ``uaq_monitor``:

    schema_version   1
    algorithm        'energy-dqn', 'dqn', 'qrdqn', 'energy-qrdqn', 'ensemble'; imported
                     models: 'sb3-dqn', 'sb3-qrdqn', 'sb3-a2c', 'sb3-ppo', or the caller's name
    q_kind           'dqn' | 'qrdqn' | 'ensemble' | 'actor_critic'
    env_id           gymnasium id of the training env
    observation      {shape, dtype: 'float32', stored_dtype, low, high} (None = unbounded)
    n_actions        int
    reg_weight       lambda of eq. 7 (0 for baselines)
    e_out            energy margin E_out
    training_steps, seed, eval_return, package_version
    weights_sha256   SHA-256 of the checkpoint's weights file
    score_output     the default graph output to threshold: 'energy', 'ensemble_score', or
                     for actor-critic models 'value' (the paper's A2C / PPO baseline)
    score_outputs    optional: every output that may be thresholded (default [score_output]);
                     actor-critic models offer 'value' and 'neg_entropy'
    score_direction  'higher_is_in_distribution'
    source           optional: where an imported model came from ({kind, file, sha256, ...})

Graph outputs (B = batch): Q-models (q_kind 'dqn', 'qrdqn', 'ensemble') have ``q_values``
[B, A], ``energy`` [B] and ``action`` [B]; actor-critic models have ``logits`` [B, A] (the
policy's unnormalised log-probabilities), ``action`` [B] (the most probable action),
``value`` [B] (V(s)) and ``neg_entropy`` [B] (minus the policy's entropy). Every score is
higher = in-distribution.

A model's identity (what a calibration is paired with) is the SHA-256 of the ONNX file.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from uaq_monitor.errors import ArtifactError
from uaq_monitor.versioned import parse_versioned

METADATA_KEY = "uaq_monitor"
SCHEMA_VERSION = 1
REQUIRED = (
    "schema_version", "algorithm", "env_id", "observation", "n_actions",
    "score_output", "score_direction",
)  # fmt: skip
#: The per-action output each kind of model has, and the outputs its graph must carry.
ACTOR_CRITIC = "actor_critic"
ACTION_VALUES = {ACTOR_CRITIC: "logits"}
GRAPH_OUTPUTS = {ACTOR_CRITIC: ("logits", "action", "value", "neg_entropy")}
Q_GRAPH_OUTPUTS = ("q_values", "energy", "action")
#: The direction of every score in this project.
SCORE_DIRECTION = "higher_is_in_distribution"
MODEL_FILE = "model.onnx"
CALIBRATION_FILE = "calibration.json"


def score_output_for(ensemble: bool) -> str:
    """The graph output that carries the OOD score (higher = in-distribution)."""
    return "ensemble_score" if ensemble else "energy"


def bundled_dir() -> Path:
    """Where the bundled models live: ``uaq_monitor/bundled`` in an installed wheel, the
    top-level ``models/`` folder in a source checkout (and an editable install)."""
    pkg = Path(__file__).resolve().parent
    for d in (pkg / "bundled", pkg.parent / "models"):
        if d.is_dir():
            return d
    return pkg / "bundled"


def bundled_models() -> list[str]:
    d = bundled_dir()
    return sorted(p.parent.name for p in d.glob(f"*/{MODEL_FILE}")) if d.is_dir() else []


def resolve_model(model: str | Path) -> tuple[Path, str | None]:
    """A path, or the name of a bundled model -> (path of the ONNX file, display name): the
    bundled name, the file's stem, or None for a file named ``model.onnx`` outside the bundled
    models (its folder's name says nothing: "models" in the Kubernetes deployment, "" in the
    current folder; :func:`metadata_name` names it)."""
    p = Path(model)
    if p.is_dir():
        p = p / MODEL_FILE
    if p.is_file():
        if p.name != MODEL_FILE:
            return p, p.stem
        bundled = p.resolve().parent.parent == bundled_dir().resolve()
        return p, p.parent.name if bundled else None
    if isinstance(model, str) and "/" not in model and model in bundled_models():
        return bundled_dir() / model / MODEL_FILE, model
    raise ArtifactError(
        f"no model at {str(model)!r}: not a file, and not a bundled model "
        f"(bundled: {', '.join(bundled_models()) or 'none'})"
    )


def session_options(intra_op_threads: int = 1, inter_op_threads: int = 1, spinning: bool = False):
    """Low-latency defaults: one thread, no spin-waiting, sequential execution."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(intra_op_threads)
    so.inter_op_num_threads = int(inter_op_threads)
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    allow = "1" if spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", allow)
    so.add_session_config_entry("session.inter_op.allow_spinning", allow)
    so.log_severity_level = 3
    return so


@dataclass
class ModelArtifact:
    """A loaded, validated model: path, name, metadata, SHA-256 and an onnxruntime session."""

    path: Path
    name: str
    metadata: dict[str, Any]
    sha256: str
    session: Any = field(repr=False)
    options: dict[str, Any] = field(default_factory=dict, repr=False)
    #: The output this artifact thresholds: the metadata's default unless ``score=`` chose one.
    score_output: str = ""

    def __post_init__(self) -> None:
        self.score_output = self.score_output or str(self.metadata["score_output"])

    def __getstate__(self) -> dict[str, Any]:
        # A session cannot be pickled: keep where the model is and reload it on unpickling
        # (deep copies, subprocess vector envs), refusing a file that changed meanwhile.
        state = dict(self.__dict__)
        state.pop("session")
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        fresh = load_artifact(state["path"], **state["options"])
        if fresh.sha256 != state["sha256"]:
            raise ArtifactError(f"{state['path']} changed since it was loaded")
        self.__dict__.update(state, session=fresh.session)

    @cached_property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.metadata["observation"]["shape"])

    @property
    def frames(self) -> bool:
        """Observations of more than one axis (an Atari frame stack): the monitor scores
        them with the frames' change score and the inverse-dynamics model, vectors with the
        dynamics model."""
        return len(self.obs_shape) > 1

    @cached_property
    def n_actions(self) -> int:
        return int(self.metadata["n_actions"])

    @property
    def score_outputs(self) -> list[str]:
        """Every output that may be thresholded (higher = in-distribution)."""
        return score_outputs(self.metadata)

    @property
    def action_values_output(self) -> str:
        """The per-action output [B, A]: ``q_values``, or ``logits`` for actor-critic models."""
        return ACTION_VALUES.get(str(self.metadata.get("q_kind")), "q_values")

    def summary(self) -> dict[str, Any]:
        m = self.metadata
        return {
            "name": self.name,
            "sha256": self.sha256,
            "algorithm": m["algorithm"],
            "env_id": m["env_id"],
            "package_version": m.get("package_version"),
        }


def metadata_name(meta: dict[str, Any]) -> str:
    """A model's name from its metadata: ``<algorithm>-<env id>``, lowercase, with characters
    outside ``[a-z0-9._-]`` replaced by '-' (``energy-dqn-cartpole-v1``)."""
    raw = f"{meta.get('algorithm', 'model')}-{meta.get('env_id', '')}".lower().strip("-")
    return re.sub(r"[^a-z0-9._-]+", "-", raw).strip("-") or "model"


def load_artifact(
    model: str | Path,
    *,
    name: str | None = None,
    intra_op_threads: int = 1,
    inter_op_threads: int = 1,
    spinning: bool = False,
    score: str | None = None,
) -> ModelArtifact:
    """Load and validate a model; raises :class:`ArtifactError` on anything but a good one.

    ``score`` picks the output to threshold among the model's ``score_outputs`` (default:
    its ``score_output``). ``name`` overrides the model's name (:func:`resolve_model`).
    """
    import onnxruntime as ort

    path, default_name = resolve_model(model)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ArtifactError(f"cannot read {path}: {exc}") from exc
    try:
        sess = ort.InferenceSession(
            data,
            sess_options=session_options(intra_op_threads, inter_op_threads, spinning),
            providers=["CPUExecutionProvider"],
        )
    except Exception as exc:  # onnxruntime raises several private exception types
        raise ArtifactError(f"{path} is not a loadable ONNX model: {exc}") from exc
    raw = sess.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    if raw is None:
        raise ArtifactError(
            f"{path} is an ONNX model but not a uaq-monitor model "
            f"(no {METADATA_KEY!r} metadata; export one with `uaq export`)"
        )
    meta = parse_versioned(
        raw, f"{path}: the {METADATA_KEY!r} metadata", version=SCHEMA_VERSION,
        error=ArtifactError, version_key="schema_version",
    )  # fmt: skip
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ArtifactError(f"{path}: metadata lacks {missing}")
    _check_graph(path, sess, meta)
    if score is not None and score not in score_outputs(meta):
        raise ArtifactError(
            f"{path}: no score output {score!r}; this model offers {score_outputs(meta)}"
        )
    options = {
        "intra_op_threads": intra_op_threads,
        "inter_op_threads": inter_op_threads,
        "spinning": spinning,
        "score": score,
    }
    digest = hashlib.sha256(data).hexdigest()
    name = name or default_name or metadata_name(meta)
    return ModelArtifact(path, name, meta, digest, sess, options, score or "")


def score_outputs(meta: dict[str, Any]) -> list[str]:
    """The outputs of a model's metadata that may be thresholded, default first."""
    default = str(meta["score_output"])
    extra = meta.get("score_outputs") or []
    return [default, *(str(o) for o in extra if o != default)]


def _check_graph(path: Path, sess, meta: dict[str, Any]) -> None:
    inputs = sess.get_inputs()
    if len(inputs) != 1 or inputs[0].name != "obs" or inputs[0].type != "tensor(float)":
        got = [(i.name, i.type) for i in inputs]
        raise ArtifactError(f"{path}: expected one float32 input 'obs', got {got}")
    shape = list(meta["observation"]["shape"])
    if list(inputs[0].shape[1:]) != shape:
        raise ArtifactError(f"{path}: input shape {inputs[0].shape[1:]} != metadata shape {shape}")
    outputs = {o.name for o in sess.get_outputs()}
    need = {*GRAPH_OUTPUTS.get(str(meta.get("q_kind")), Q_GRAPH_OUTPUTS), *score_outputs(meta)}
    if not need <= outputs:
        raise ArtifactError(f"{path}: outputs {sorted(outputs)} lack {sorted(need - outputs)}")
