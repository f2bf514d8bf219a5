from __future__ import annotations

import numpy as np
import pytest

from participation.base import ModelError
from participation.baselines import Majority
from participation.dataset import FEATURE_COLUMNS, build_dataset
from participation.psobp import (
    PAPER_SPACE_DIMENSION,
    PSOBP,
    BPConfig,
    PSOConfig,
    TrainingProgress,
    _mse_and_gradient,
    fit_plain_bp,
    forward,
    network_dimension,
    nguyen_widrow,
    pso_search,
    swarm_mse,
    train_bp,
)
from tests.participation.records import sweep_records


def _problem(n: int = 20, n_in: int = 7, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, n_in))
    t = np.tanh(x @ rng.normal(size=n_in)) * 0.8
    return x, t


def test_table3_defaults() -> None:
    bp, pso = BPConfig(), PSOConfig()
    assert (bp.hidden, bp.epochs, bp.learning_rate, bp.momentum) == (9, 1000, 0.01, 0.01)
    assert (bp.min_error, bp.min_gradient) == (1e-5, 1e-6)
    assert (pso.swarm, pso.iterations, pso.inertia, pso.c1, pso.c2) == (30, 100, 0.9, 2.0, 2.0)


def test_the_7_9_1_network_has_the_papers_82_dimensions() -> None:
    assert network_dimension(7, 9, 1) == 7 * 9 + 9 + 9 + 1 == 82 == PAPER_SPACE_DIMENSION
    assert PSOBP().dimension == 82
    assert PSOBP(inputs=FEATURE_COLUMNS).dimension == 4 * 9 + 9 + 9 + 1
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    predictor = PSOBP(pso=PSOConfig(swarm=3, iterations=2), bp=BPConfig(epochs=3)).fit(data)
    assert predictor.weights.shape == (82,)
    assert predictor.search is not None and predictor.search.best.shape == (82,)


def test_swarm_mse_is_the_mse_of_each_particles_network() -> None:
    x, t = _problem()
    rng = np.random.default_rng(1)
    positions = rng.uniform(-1.0, 1.0, size=(5, network_dimension(7)))
    expected = [np.mean((forward(p, x, 9) - t) ** 2) for p in positions]
    np.testing.assert_allclose(swarm_mse(positions, x, t, 9), expected, rtol=1e-12)


def test_gradient_matches_finite_differences() -> None:
    x, t = _problem(n=12, n_in=3)
    w = np.random.default_rng(2).normal(scale=0.7, size=network_dimension(3, 4))
    _, gradient = _mse_and_gradient(w, x, t, 4)
    h = 1e-6
    numeric = np.empty_like(w)
    for i in range(w.size):
        step = np.zeros_like(w)
        step[i] = h
        plus = np.mean((forward(w + step, x, 4) - t) ** 2)
        minus = np.mean((forward(w - step, x, 4) - t) ** 2)
        numeric[i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-9)


def test_one_epoch_is_the_traingdm_update() -> None:
    x, t = _problem(n=10, n_in=2)
    w0 = np.random.default_rng(3).normal(size=network_dimension(2, 3))
    config = BPConfig(hidden=3, epochs=1, learning_rate=0.2, momentum=0.3)
    _, g = _mse_and_gradient(w0, x, t, 3)
    result = train_bp(w0, x, t, config)
    # The first step has no momentum yet: Δw = −lr·(1 − mc)·∇E.
    np.testing.assert_allclose(result.weights, w0 - 0.2 * 0.7 * g)
    assert result.epochs == 1 and result.stop_reason == "epochs"


def test_bp_lowers_the_error_and_stops_on_each_criterion() -> None:
    x, t = _problem()
    w0 = nguyen_widrow(7, 9, np.random.default_rng(4))
    start = np.mean((forward(w0, x, 9) - t) ** 2)
    trained = train_bp(w0, x, t, BPConfig(learning_rate=0.1))
    assert trained.mse < start
    assert trained.epochs == 1000 and trained.stop_reason == "epochs"
    goal = train_bp(w0, x, t, BPConfig(min_error=start * 2.0))
    assert (goal.epochs, goal.stop_reason) == (0, "min error")
    flat = train_bp(w0, x, t, BPConfig(min_gradient=1e9))
    assert (flat.epochs, flat.stop_reason) == (0, "min gradient")


def test_pso_keeps_the_best_and_stays_in_bounds() -> None:
    x, t = _problem()
    config = PSOConfig(swarm=10, iterations=30, position_bound=0.8, velocity_bound=0.3)
    result = pso_search(x, t, 9, config, np.random.default_rng(5))
    history = np.array(result.history)
    assert history.size == 31
    assert np.all(np.diff(history) <= 0.0)  # the global best never gets worse
    assert history[-1] < history[0]
    assert result.best_mse == pytest.approx(swarm_mse(result.best[None, :], x, t, 9)[0])
    assert np.all(np.abs(result.best) <= 0.8)


def test_fit_is_deterministic_for_a_seed() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    quick = {"pso": PSOConfig(swarm=8, iterations=10), "bp": BPConfig(epochs=50)}
    a = PSOBP(seed=11, **quick).fit(data).predict(data)  # type: ignore[arg-type]
    b = PSOBP(seed=11, **quick).fit(data).predict(data)  # type: ignore[arg-type]
    c = PSOBP(seed=12, **quick).fit(data).predict(data)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert PSOBP(seed=3).with_seed(12) == PSOBP(seed=12)


def test_progress_reports_every_iteration_and_every_50_epochs() -> None:
    seen: list[TrainingProgress] = []
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    PSOBP(progress=seen.append, pso=PSOConfig(iterations=7)).fit(data)
    pso = [p for p in seen if p.stage == "pso"]
    bp = [p for p in seen if p.stage == "bp"]
    assert [p.step for p in pso] == list(range(1, 8))
    assert all(p.total == 7 for p in pso)
    assert [p.step for p in bp] == list(range(50, 1001, 50))
    assert all(p.total == 1000 for p in bp)
    losses = [p.loss for p in pso]
    assert losses == sorted(losses, reverse=True)


def test_pso_bp_learns_the_rule_better_than_chance() -> None:
    records = sweep_records("A", preferred_n=25.0, answer_noise=0.0, feature_noise=0.0)
    train = build_dataset(records[::2])
    test = build_dataset(records[1::2])
    error = np.mean(np.abs(PSOBP().fit(train).predict(test) - test.y))
    chance = np.mean(np.abs(Majority().fit(train).predict(test) - test.y))
    assert error < 0.5 * chance


def test_plain_bp_uses_random_initial_weights_and_no_swarm() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    plain = fit_plain_bp(data, FEATURE_COLUMNS, BPConfig(epochs=10), seed=1)
    assert plain.search is None and plain.training.epochs == 10
    assert plain.weights.shape == (network_dimension(4),)


def test_too_few_sessions_and_bad_settings_are_refused() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0)[:2])
    with pytest.raises(ModelError, match="at least 3 sessions"):
        PSOBP().fit(data)
    with pytest.raises(ModelError, match="momentum"):
        BPConfig(momentum=1.0)
    with pytest.raises(ModelError, match="position_bound"):
        PSOConfig(position_bound=0.0)


def test_scaling_is_fitted_on_the_training_data_only() -> None:
    data = build_dataset(sweep_records("A", preferred_n=25.0))
    ordered = np.argsort(data.matrix(("mav_n",))[:, 0])
    train, test = data.subset(ordered[:20]), data.subset(ordered[20:])
    quick = PSOBP(pso=PSOConfig(swarm=4, iterations=2), bp=BPConfig(epochs=2))
    predictor = quick.fit(train)
    z_train = predictor.x_scaler.transform(train.matrix(predictor.inputs))
    assert z_train[:, 0].min() == -1.0 and z_train[:, 0].max() == 1.0
    # The held-out sessions (the 10 largest MAVs) lie beyond the training range.
    z_test = predictor.x_scaler.transform(test.matrix(predictor.inputs))
    assert z_test[:, 0].min() > 1.0
    y_span = predictor.y_scaler.inverse(np.array([[-1.0], [1.0]]))[:, 0]
    assert y_span.tolist() == [train.y.min(), train.y.max()]
