"""Time to train a per-subject PSO-BP model (Table 3 settings) — target: under 30 s here.

A virtual patient (``sample_profile`` of ``--seed``) is run through the paper's 30-task sweep
on the simulated robot (``backend.cohort``; ``--task-seconds`` each, not timed as training),
and the PSO-BP model of ``participation.psobp`` — swarm 30 × 100 iterations over the 82
weights of the 7-9-1 network, then 1000 epochs of BP — is trained on its 30 answered sessions
``--repeats`` times with different seeds. Prints the wall and CPU time per training (median
and worst), and, for comparison, the same for every baseline.

    .venv/bin/python bench/bench_psobp.py [--seed S] [--repeats R] [--task-seconds T]
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import random
import statistics
import time

from backend.cohort import plan_tasks, simulate_subject
from controller.robot.patient import sample_profile
from participation.dataset import SessionRecord, build_dataset
from participation.evaluate import default_models
from participation.psobp import PSOBP


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--task-seconds", type=float, default=20.0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"machine: {platform.platform()}, CPython {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, load average {load}")  # fmt: skip
    rng = random.Random(args.seed)
    profile = sample_profile(rng)
    tasks = plan_tasks(30, rng)
    wall0 = time.perf_counter()
    records = []
    for i, sim in enumerate(simulate_subject(profile, tasks, seed=rng.getrandbits(32),
                                             task_s=args.task_seconds)):  # fmt: skip
        f, p = sim.summary.features, sim.task.params
        assert f is not None, "a simulated task without active samples"
        records.append(
            SessionRecord(
                session_id=i, subject="bench", mode=sim.task.mode, mav_n=f.mav_n, rms_n=f.rms_n,
                var_n2=f.var_n2, zc=f.zc, k_l_mm_per_n_s=p.k_l_mm_per_n_s, f_i_n=p.f_i_n,
                v_lm_mm_s=p.v_lm_mm_s, score=sim.answer.score,
            )
        )  # fmt: skip
    data = build_dataset(records)
    print(f"simulated {len(data)} answered sessions of {args.task_seconds:g} s in "
          f"{time.perf_counter() - wall0:.1f} s wall (not part of the training time)")  # fmt: skip

    model = PSOBP()
    print(f"PSO-BP: {len(model.inputs)}-{model.bp.hidden}-1 network, search space "
          f"{model.dimension} dimensions, swarm {model.pso.swarm} × {model.pso.iterations} "
          f"iterations, BP {model.bp.epochs} epochs")  # fmt: skip
    for candidate in default_models():
        walls, cpus = [], []
        for r in range(args.repeats):
            seeded = candidate.with_seed(r) if hasattr(candidate, "with_seed") else candidate
            w0, c0 = time.perf_counter(), time.process_time()
            seeded.fit(data)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
        print(f"  {candidate.name:9s} training: median {statistics.median(walls) * 1e3:8.1f} ms "
              f"wall ({statistics.median(cpus) * 1e3:8.1f} ms CPU), worst "
              f"{max(walls) * 1e3:8.1f} ms wall over {args.repeats} fits")  # fmt: skip
    print("target: a per-subject PSO-BP model in under 30 s")


if __name__ == "__main__":
    main()
