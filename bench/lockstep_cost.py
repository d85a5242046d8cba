"""What lockstep stepping costs beyond the environments' own work, in one run.

    python bench/lockstep_cost.py [--num-envs 4] [--workers 2] [--steps 600] [--gap-ms 0.3]

The environment workers of ``MetaVectorEnv`` (the same ``EnvServer``, ML-10's training tasks)
step one meta-episode in alternating phases of ``--steps`` steps each:

  back to back  each worker steps its environments without waiting for the caller
  lockstep      the caller sends every worker its step and waits for all replies (what
                ``craft finetune`` and SB3 do), with no work of its own between steps
  lockstep+gap  the same, the caller busy for ``--gap-ms`` between steps (a learner's act)

For each phase: the workers' busy time per step (inside ``EnvServer.call``) and, for the
lockstep phases, the caller's time per vector step. The phases take turns three times so that
the machine's drift falls on all of them; the means are printed at the end.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
import warnings

import numpy as np


def _worker(pipe, tasks, indices, steps_per_meta: int) -> None:
    from craft_data.vector_env import EnvServer

    warnings.simplefilter("ignore")
    server = EnvServer(tasks, indices, steps_per_meta // 500, 500, seed=0)
    server.call("reset", None)
    places = list(range(len(indices)))
    actions = np.random.default_rng(0).uniform(-1, 1, (len(indices), 4)).astype(np.float32)
    busy, calls = 0.0, 0
    while True:
        command, payload = pipe.recv()
        if command == "close":
            break
        if command == "stats":
            pipe.send(busy / max(calls, 1))
            busy, calls = 0.0, 0
        elif command == "back_to_back":
            start = time.perf_counter()
            for _ in range(payload):
                server.call("step", (places, actions))
            pipe.send((time.perf_counter() - start) / payload)
        else:
            start = time.perf_counter()
            reply = server.call(command, payload)
            busy += time.perf_counter() - start
            calls += 1
            pipe.send(reply)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=600, help="steps per phase")
    parser.add_argument("--gap-ms", type=float, default=0.3)
    args = parser.parse_args()
    from craft_data.benchmarks import load_benchmark

    tasks = list(load_benchmark("ML10", "train", 50, 0))
    slices = [list(range(args.num_envs))[w::args.workers] for w in range(args.workers)]
    phases = ["back to back", "lockstep", "lockstep+gap"] * 3
    steps_per_meta = -(-len(phases) * args.steps // 500) * 500  # one meta-episode for all
    context = mp.get_context("spawn")
    pipes = []
    for indices in slices:
        parent, child = context.Pipe()
        context.Process(target=_worker, daemon=True,
                        args=(child, tasks, indices, steps_per_meta)).start()
        pipes.append(parent)
    actions = [np.random.default_rng(1 + w).uniform(-1, 1, (len(s), 4)).astype(np.float32)
               for w, s in enumerate(slices)]
    gap = args.gap_ms / 1e3
    results: dict[str, list[tuple[float, float]]] = {p: [] for p in phases}
    print(f"{args.num_envs} envs over {args.workers} workers, {args.steps} steps a phase")
    for phase in phases:
        if phase == "back to back":
            for p in pipes:
                p.send(("back_to_back", args.steps))
            busy = [p.recv() for p in pipes]
            vector = float("nan")
        else:
            start = time.perf_counter()
            for _ in range(args.steps):
                for p, a, s in zip(pipes, actions, slices, strict=True):
                    p.send(("step", (list(range(len(s))), a)))
                for p in pipes:
                    reply = p.recv()
                    if hasattr(reply, "traceback"):
                        raise RuntimeError(reply.traceback)
                if phase == "lockstep+gap":
                    until = time.perf_counter() + gap
                    while time.perf_counter() < until:
                        pass
            vector = (time.perf_counter() - start) / args.steps
            for p in pipes:
                p.send(("stats", None))
            busy = [p.recv() for p in pipes]
        results[phase].append((max(busy), vector))
        print(f"  {phase:<13} busiest worker {max(busy) * 1e3:5.2f} ms/step"
              + ("" if np.isnan(vector) else f", vector step {vector * 1e3:5.2f} ms"),
              flush=True)
    print("means:")
    for phase, rows in results.items():
        busy, vector = np.mean(rows, axis=0) * 1e3
        print(f"  {phase:<13} busiest worker {busy:5.2f} ms/step"
              + ("" if np.isnan(vector) else f", vector step {vector:5.2f} ms"))
    for p in pipes:
        p.send(("close", None))


if __name__ == "__main__":
    main()
