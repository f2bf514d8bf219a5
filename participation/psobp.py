"""PSO-BP: a back-propagation network whose initial weights a particle swarm searches (§3.3).

The network (MATLAB ``newff`` shape as PSO-BP code uses it): ``n`` inputs → ``H`` tanh
("tansig") hidden units → 1 linear ("purelin") output. Its weights and biases, flattened as
``[W1 (H×n, row-major), b1 (H), W2 (H), b2 (1)]``, make the search space of the swarm, of
dimension ``H·n + H + H + 1``: with the 4 MCF features and the 3 FPVC parameters as inputs and
H = 9, that is 7·9 + 9 + 9 + 1 = **82**, Table 3's space dimension.

Table 3's settings are the defaults:

- **BP** (MATLAB ``traingdm``, batch gradient descent with momentum on the mean squared error):
  1000 epochs, learning rate 0.01, momentum 0.01; training stops early when the error reaches
  1e-5 or the gradient norm falls below 1e-6. Update: Δw ← mc·Δw − lr·(1 − mc)·∇E.
- **PSO**: swarm 30, 100 iterations, inertia 0.9, c1 = c2 = 2, the standard update
  v ← w·v + c1·r1·(pbest − x) + c2·r2·(gbest − x) with r1, r2 uniform in [0, 1) per dimension.
  The fitness of a particle is the training-set MSE of the network with its weights (untrained:
  running 1000 BP epochs per particle and iteration would cost 3·10⁶ epochs per fit).

Not in the paper, chosen here and stated: positions are bounded to ±``position_bound`` (1.0)
and velocities to ±``velocity_bound`` (0.5) — without a clamp, inertia 0.9 with c1 = c2 = 2
diverges; no validation split stops BP early (Table 3 names none, and ~20 training sessions
leave nothing to spare). Inputs and the target are mapped to [−1, 1] by
:class:`~participation.dataset.MinMaxScaler` fitted on the training data (MATLAB
``mapminmax``), and predictions mapped back.

Everything is deterministic for a seed (one ``numpy`` generator per fit). ``progress`` is
called after every PSO iteration and every ``report_every`` BP epochs with a
:class:`TrainingProgress`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final, Literal

import numpy as np

from participation.base import Array, ModelError
from participation.dataset import PAPER_INPUTS, Dataset, MinMaxScaler

__all__ = [
    "DEFAULT_BP",
    "DEFAULT_PSO",
    "PAPER_SPACE_DIMENSION",
    "PSOBP",
    "BPConfig",
    "BPResult",
    "NetworkPredictor",
    "PSOConfig",
    "PSOResult",
    "ProgressCallback",
    "TrainingProgress",
    "fit_plain_bp",
    "forward",
    "network_dimension",
    "nguyen_widrow",
    "pso_search",
    "swarm_mse",
    "train_bp",
]

PAPER_SPACE_DIMENSION: Final = 82
"""Table 3's space dimension: the 7-9-1 network's weights and biases."""

MIN_TRAINING_SESSIONS: Final = 3
"""Fewest sessions a network is fitted to."""


@dataclass(frozen=True, slots=True)
class TrainingProgress:
    """Where a fit is: ``stage`` "pso" (iteration ``step`` of ``total``) or "bp" (epoch), with
    the best training MSE so far in scaled units (``loss``)."""

    stage: Literal["pso", "bp"]
    step: int
    total: int
    loss: float


ProgressCallback = Callable[[TrainingProgress], None]


@dataclass(frozen=True)
class BPConfig:
    """Back-propagation settings (Table 3) and the hidden layer size.

    Attributes:
        hidden: hidden tanh units (9: the 7-9-1 network).
        epochs: most training epochs (1000).
        learning_rate: lr (0.01).
        momentum: mc (0.01).
        min_error: stop when the training MSE (scaled units) is at or below it (1e-5).
        min_gradient: stop when the gradient norm falls below it (1e-6).
        report_every: epochs between progress reports.
    """

    hidden: int = 9
    epochs: int = 1000
    learning_rate: float = 0.01
    momentum: float = 0.01
    min_error: float = 1e-5
    min_gradient: float = 1e-6
    report_every: int = 50

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ModelError(f"hidden must be ≥ 1, got {self.hidden}")
        if self.epochs < 0:
            raise ModelError(f"epochs must be ≥ 0, got {self.epochs}")
        if not self.learning_rate > 0.0:
            raise ModelError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0.0 <= self.momentum < 1.0:
            raise ModelError(f"momentum must be in [0, 1), got {self.momentum}")
        if self.min_error < 0.0 or self.min_gradient < 0.0:
            raise ModelError("min_error and min_gradient must be ≥ 0")
        if self.report_every < 1:
            raise ModelError(f"report_every must be ≥ 1, got {self.report_every}")


DEFAULT_BP: Final = BPConfig()
"""Table 3's BP settings."""


@dataclass(frozen=True)
class PSOConfig:
    """Particle swarm settings (Table 3) and the search box (ours).

    Attributes:
        swarm: particles (30).
        iterations: iterations (100).
        inertia: w (0.9).
        c1, c2: acceleration coefficients (2, 2).
        position_bound: weights are searched in [−b, b].
        velocity_bound: velocities are clamped to [−b, b].
    """

    swarm: int = 30
    iterations: int = 100
    inertia: float = 0.9
    c1: float = 2.0
    c2: float = 2.0
    position_bound: float = 1.0
    velocity_bound: float = 0.5

    def __post_init__(self) -> None:
        if self.swarm < 1 or self.iterations < 0:
            raise ModelError(f"swarm must be ≥ 1 and iterations ≥ 0, got {self.swarm}, "
                             f"{self.iterations}")  # fmt: skip
        for name in ("position_bound", "velocity_bound"):
            if not getattr(self, name) > 0.0:
                raise ModelError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.inertia < 0.0 or self.c1 < 0.0 or self.c2 < 0.0:
            raise ModelError("inertia, c1 and c2 must be ≥ 0")


DEFAULT_PSO: Final = PSOConfig()
"""Table 3's swarm settings."""


def network_dimension(n_inputs: int, hidden: int = 9, n_outputs: int = 1) -> int:
    """Weights and biases of an ``n_inputs``-``hidden``-``n_outputs`` network (82 for 7-9-1)."""
    return n_inputs * hidden + hidden + hidden * n_outputs + n_outputs


def _unpack(weights: Array, n_inputs: int, hidden: int) -> tuple[Array, Array, Array, float]:
    a = n_inputs * hidden
    w1 = weights[:a].reshape(hidden, n_inputs)
    b1 = weights[a : a + hidden]
    w2 = weights[a + hidden : a + 2 * hidden]
    return w1, b1, w2, float(weights[a + 2 * hidden])


def forward(weights: Array, x: Array, hidden: int) -> Array:
    """Network outputs for inputs ``x`` (n, n_inputs), scaled units; ``weights`` flattened."""
    w1, b1, w2, b2 = _unpack(weights, x.shape[1], hidden)
    h = np.tanh(x @ w1.T + b1)
    return np.asarray(h @ w2 + b2, dtype=np.float64)


def swarm_mse(positions: Array, x: Array, t: Array, hidden: int) -> Array:
    """MSE on (x, t) of each particle's network; ``positions`` (swarm, dimension) → (swarm,)."""
    s, n_in = positions.shape[0], x.shape[1]
    a = n_in * hidden
    w1 = positions[:, :a].reshape(s, hidden, n_in)
    b1 = positions[:, a : a + hidden]
    w2 = positions[:, a + hidden : a + 2 * hidden]
    b2 = positions[:, a + 2 * hidden]
    h = np.tanh(np.einsum("shi,ni->snh", w1, x) + b1[:, None, :])
    y = np.einsum("snh,sh->sn", h, w2) + b2[:, None]
    return np.asarray(np.mean((y - t[None, :]) ** 2, axis=1), dtype=np.float64)


def _mse_and_gradient(weights: Array, x: Array, t: Array, hidden: int) -> tuple[float, Array]:
    w1, b1, w2, b2 = _unpack(weights, x.shape[1], hidden)
    h = np.tanh(x @ w1.T + b1)
    e = h @ w2 + b2 - t
    n = x.shape[0]
    de = 2.0 * e / n
    dh = np.outer(de, w2) * (1.0 - h * h)
    gradient = np.concatenate(((dh.T @ x).ravel(), dh.sum(axis=0), h.T @ de, [de.sum()]))
    return float(np.mean(e * e)), gradient


@dataclass(frozen=True)
class BPResult:
    """A BP run: final ``weights``, their training ``mse`` (scaled units), ``epochs`` run and
    why it stopped ("epochs", "min error" or "min gradient")."""

    weights: Array
    mse: float
    epochs: int
    stop_reason: str


def train_bp(
    weights: Array,
    x: Array,
    t: Array,
    config: BPConfig,
    progress: ProgressCallback | None = None,
) -> BPResult:
    """Batch gradient descent with momentum (``traingdm``) from ``weights``.

    Args:
        weights: initial flattened weights (not modified).
        x: inputs (n, n_inputs), scaled; t: targets (n,), scaled.
        config: Table 3's BP settings.
        progress: called every ``config.report_every`` epochs and at the end.

    Returns:
        the trained weights and how training ended.
    """
    w = np.array(weights, dtype=np.float64)
    step = np.zeros_like(w)
    lr, mc = config.learning_rate, config.momentum
    mse, gradient = _mse_and_gradient(w, x, t, config.hidden)
    epoch = 0
    reason = "epochs"
    while True:
        if mse <= config.min_error:
            reason = "min error"
            break
        if math.sqrt(float(gradient @ gradient)) < config.min_gradient:
            reason = "min gradient"
            break
        if epoch >= config.epochs:
            break
        step = mc * step - lr * (1.0 - mc) * gradient
        w += step
        epoch += 1
        mse, gradient = _mse_and_gradient(w, x, t, config.hidden)
        if progress is not None and epoch % config.report_every == 0:
            progress(TrainingProgress("bp", epoch, config.epochs, mse))
    if progress is not None and epoch % config.report_every != 0:
        progress(TrainingProgress("bp", epoch, config.epochs, mse))
    return BPResult(weights=w, mse=mse, epochs=epoch, stop_reason=reason)


@dataclass(frozen=True)
class PSOResult:
    """The swarm's best position (flattened weights), its MSE and the best MSE per iteration
    (``history[0]`` is the initial swarm's)."""

    best: Array
    best_mse: float
    history: tuple[float, ...]


def pso_search(
    x: Array,
    t: Array,
    hidden: int,
    config: PSOConfig,
    rng: np.random.Generator,
    *,
    progress: ProgressCallback | None = None,
) -> PSOResult:
    """Search the network's weights for the lowest training MSE (the initial weights of BP).

    Args:
        x: inputs (n, n_inputs), scaled; t: targets (n,), scaled.
        hidden: hidden units.
        config: the swarm's settings.
        rng: the random stream (positions, velocities, r1 and r2).
        progress: called after each iteration.

    Returns:
        the best position found and the MSE history.
    """
    dimension = network_dimension(x.shape[1], hidden)
    bound, vbound = config.position_bound, config.velocity_bound
    positions = rng.uniform(-bound, bound, size=(config.swarm, dimension))
    velocities = rng.uniform(-vbound, vbound, size=(config.swarm, dimension))
    fitness = swarm_mse(positions, x, t, hidden)
    personal = positions.copy()
    personal_fitness = fitness.copy()
    g = int(np.argmin(fitness))
    best, best_fitness = positions[g].copy(), float(fitness[g])
    history = [best_fitness]
    for iteration in range(1, config.iterations + 1):
        r1 = rng.random(positions.shape)
        r2 = rng.random(positions.shape)
        velocities = (
            config.inertia * velocities
            + config.c1 * r1 * (personal - positions)
            + config.c2 * r2 * (best[None, :] - positions)
        )
        np.clip(velocities, -vbound, vbound, out=velocities)
        positions += velocities
        np.clip(positions, -bound, bound, out=positions)
        fitness = swarm_mse(positions, x, t, hidden)
        improved = fitness < personal_fitness
        personal[improved] = positions[improved]
        personal_fitness[improved] = fitness[improved]
        g = int(np.argmin(personal_fitness))
        if personal_fitness[g] < best_fitness:
            best, best_fitness = personal[g].copy(), float(personal_fitness[g])
        history.append(best_fitness)
        if progress is not None:
            progress(TrainingProgress("pso", iteration, config.iterations, best_fitness))
    return PSOResult(best=best, best_mse=best_fitness, history=tuple(history))


def nguyen_widrow(n_inputs: int, hidden: int, rng: np.random.Generator) -> Array:
    """Random initial weights as MATLAB's ``initnw`` draws them for inputs in [−1, 1].

    Hidden layer: uniform directions scaled to 0.7·H^(1/n) with biases spread over ±that;
    output layer: uniform in [−0.5, 0.5]. Returns the flattened weight vector.
    """
    beta = 0.7 * hidden ** (1.0 / n_inputs)
    w1 = rng.uniform(-1.0, 1.0, size=(hidden, n_inputs))
    norms = np.linalg.norm(w1, axis=1, keepdims=True)
    w1 = beta * w1 / np.where(norms > 0.0, norms, 1.0)
    b1 = rng.uniform(-beta, beta, size=hidden)
    w2 = rng.uniform(-0.5, 0.5, size=hidden)
    b2 = rng.uniform(-0.5, 0.5, size=1)
    return np.concatenate((w1.ravel(), b1, w2, b2))


@dataclass(frozen=True)
class NetworkPredictor:
    """A trained network with the input and target scaling fitted on its training data.

    Attributes:
        inputs: the dataset columns it reads.
        x_scaler, y_scaler: input and target scaling (fitted on the training data).
        weights: flattened trained weights; hidden: hidden units.
        training: how BP ended; search: the swarm's result (None for plain BP).
    """

    inputs: tuple[str, ...]
    x_scaler: MinMaxScaler
    y_scaler: MinMaxScaler
    weights: Array
    hidden: int
    training: BPResult
    search: PSOResult | None

    def predict(self, data: Dataset) -> Array:
        """Predicted scores (raw) of ``data``'s sessions."""
        x = self.x_scaler.transform(data.matrix(self.inputs))
        z = forward(self.weights, x, self.hidden)
        return self.y_scaler.inverse(z[:, None])[:, 0]


_Scaled = tuple[MinMaxScaler, MinMaxScaler, Array, Array]


def _scaled(data: Dataset, inputs: tuple[str, ...]) -> _Scaled:
    """Input and target scalers fitted on ``data``, and the scaled inputs and targets."""
    if len(data) < MIN_TRAINING_SESSIONS:
        raise ModelError(
            f"a network needs at least {MIN_TRAINING_SESSIONS} sessions with a score, "
            f"got {len(data)}"
        )
    x_raw = data.matrix(inputs)
    x_scaler = MinMaxScaler.fit(x_raw)
    y_scaler = MinMaxScaler.fit(data.y[:, None])
    return x_scaler, y_scaler, x_scaler.transform(x_raw), y_scaler.transform(data.y[:, None])[:, 0]


@dataclass(frozen=True)
class PSOBP:
    """The paper's PSO-BP model: PSO finds the initial weights, BP trains from them.

    Attributes:
        inputs: dataset columns (default the paper's 7: MAV, RMS, VAR, ZC, k_l, F_i, V_lm).
        bp, pso: Table 3's settings.
        seed: seeds the swarm.
        progress: optional progress callback (not part of the model's identity).
    """

    inputs: tuple[str, ...] = PAPER_INPUTS
    bp: BPConfig = DEFAULT_BP
    pso: PSOConfig = DEFAULT_PSO
    seed: int = 0
    progress: ProgressCallback | None = field(default=None, compare=False, repr=False)

    @property
    def name(self) -> str:
        return "pso-bp"

    @property
    def dimension(self) -> int:
        """The swarm's search space dimension (82 for the paper's inputs)."""
        return network_dimension(len(self.inputs), self.bp.hidden)

    def fit(self, data: Dataset) -> NetworkPredictor:
        """PSO over the initial weights, then BP, on ``data`` (≥ 3 sessions with scores)."""
        x_scaler, y_scaler, x, t = _scaled(data, self.inputs)
        rng = np.random.default_rng(self.seed)
        search = pso_search(x, t, self.bp.hidden, self.pso, rng, progress=self.progress)
        trained = train_bp(search.best, x, t, self.bp, self.progress)
        return NetworkPredictor(
            self.inputs, x_scaler, y_scaler, trained.weights, self.bp.hidden, trained, search
        )

    def with_seed(self, seed: int) -> PSOBP:
        """The same model with another seed (cross-validation gives each fit its own)."""
        return PSOBP(self.inputs, self.bp, self.pso, seed, self.progress)


def fit_plain_bp(
    data: Dataset,
    inputs: tuple[str, ...],
    bp: BPConfig,
    seed: int,
    progress: ProgressCallback | None = None,
) -> NetworkPredictor:
    """The same network and BP from Nguyen–Widrow random initial weights (no swarm)."""
    x_scaler, y_scaler, x, t = _scaled(data, inputs)
    rng = np.random.default_rng(seed)
    initial = nguyen_widrow(x.shape[1], bp.hidden, rng)
    trained = train_bp(initial, x, t, bp, progress)
    return NetworkPredictor(inputs, x_scaler, y_scaler, trained.weights, bp.hidden, trained, None)
