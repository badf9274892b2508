"""`gvf collect --backend ray`: episodes simulated by Ray actors, committed by the driver.

Each of `workers` actors builds the scene once and simulates the episodes it is handed, one call per episode; the
driver hands out the missing indices as actors come free and commits every record that comes back to the
journal, so only the driver's machine writes the dataset (the cluster's nodes need the gvf package, and the
`--policy` folder for --source proposal, but not the root). Episode i depends only on (seed, i), so the dataset
is the one `--workers 1` writes. With no `ray_address` a local Ray is started for the run and stopped after
it; a killed driver takes its actors with it (Ray ends an owner's actors), and what it committed stays. An
actor that dies (or raises) gets no more episodes; the others finish the rest, then the run fails naming it,
and the same command resumes from the journal.
"""

from __future__ import annotations

import os
import socket
from typing import Callable

from gvf.pipelines.collect import Collection, CollectConfig, WorkerError, become_worker

FORWARDED_ENV = ("MUJOCO_GL", "LP_NUM_THREADS", "HF_HUB_OFFLINE")  # the renderer, its threads and LeRobot's offline mode, on every node


class EpisodeWorker:
    """A Ray actor: the collection's scene and source, simulating episodes by index."""

    def __init__(self, cfg: CollectConfig):
        become_worker(cfg)
        from gvf_data.env import TabletopEnv

        self.collection = Collection(cfg, journal=False)
        self.env = TabletopEnv(self.collection.env_config)

    def episode(self, index: int):
        """Episode `index`, its frames PNG-encoded here (the actors share the encoding, not the driver)."""
        from gvf_data.dataset import png

        record = self.collection.episode(self.env, index)
        if not self.collection.cfg.use_videos:  # (video datasets are encoded by LeRobot's writer)
            record.png = [png(image) for image in record.images]
        return record


def simulate_on_ray(collection: Collection, todo: list[int], committed: Callable[[int], None]) -> None:
    """Simulate `todo` on Ray actors and commit each episode as it arrives; `committed(k)` after the k-th."""
    import ray
    from ray.exceptions import RayError

    cfg = collection.cfg
    started_here = connect(cfg.ray_address, cfg.workers)
    actors = []
    try:
        worker = ray.remote(num_cpus=1, max_restarts=0)(EpisodeWorker)
        actors = [worker.remote(cfg) for _ in range(min(cfg.workers, len(todo)))]
        waiting, running, failures, k = list(reversed(todo)), {}, [], 0  # popped from the end: lowest index first

        def hand_out(a: int) -> None:
            if waiting:
                index = waiting.pop()
                running[actors[a].episode.remote(index)] = (a, index)

        for a in range(len(actors)):
            hand_out(a)
        while running:
            (ref,), _ = ray.wait(list(running), num_returns=1)
            a, index = running.pop(ref)
            try:
                record = ray.get(ref)
            except RayError as e:  # the actor died or the episode raised: that actor gets no more work
                failures.append(f"worker {a} on episode {index}: {type(e).__name__}: {str(e).strip().splitlines()[0][:200]}")
                continue
            collection.journal.commit(index, record)
            hand_out(a)  # before committed(k), which may publish a batch: the actor simulates meanwhile
            k += 1
            committed(k)
    finally:
        for actor in actors:
            ray.kill(actor)
        if started_here:
            ray.shutdown()
    if k < len(todo):
        raise WorkerError(f"a Ray collection worker failed ({'; '.join(failures)}); {len(collection.journal.committed())} of "
                          f"{cfg.episodes} episodes are committed: run the same command again to resume")


def connect(address: str | None, workers: int) -> bool:
    """Join the Ray cluster at `address`, or start a local one with `workers` CPUs; True if this call started Ray."""
    import ray

    if ray.is_initialized():
        return False
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    options = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR", runtime_env={"env_vars": env})
    try:
        if address is None:
            ray.init(num_cpus=workers, **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as e:
        where = f"at {address}" if address else "locally"
        raise WorkerError(f"could not start or reach Ray {where} ({type(e).__name__}: {str(e).strip().splitlines()[0][:300]}); "
                          "give the address of a running cluster (`ray start --head` prints it) or leave --ray-address "
                          "out for a local Ray. Nothing was run.") from e
    return True


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail at once, before anything is written, when nothing answers at a cluster address (Ray itself retries
    for minutes). `auto` (the cluster `ray start` left on this machine) is left to Ray."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--ray-address {address!r} is not HOST:PORT or ray://HOST:PORT (or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise WorkerError(f"no Ray cluster answers at {address} ({e}); give the address `ray start --head` printed, "
                          "or leave --ray-address out for a local Ray. Nothing was run.") from e
