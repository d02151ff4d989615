"""``run_on_cluster``: the steps of ``dipa run`` as Ray tasks on a cluster (``--cluster``).

    dipa run --task pick_place --methods dipa,bc --runs 10 --cluster ray
    dipa run --task pick_place --methods dipa,bc --runs 10 --cluster ray://head:10001

The driver's experiment folder stays the only copy that counts. Each step is one task of
``STEP_CPUS`` CPU: it is sent the files of the run's dataset that the step reads (``step_inputs``),
runs the step on its node in a temporary copy (``execute_step``, the same ``run_step`` as the
local runner) and sends back the files the step wrote, which the driver checks and lands
(``land_step``) with the same commits as the step itself makes: dataset files in one
``Transaction`` with their manifest entries, a checkpoint set through ``new_set``, an
evaluation with its ``metrics.json`` last. The outputs mark the steps done as locally, so a
driver killed and started again resumes like the local runner.

With ``shared_filesystem`` every node sees the experiment folder at the same path and a step
writes in place (``execute_step_in_place``); nothing but the step's name travels.

Faults: a task whose node or process dies is run again elsewhere by Ray (``NODE_RETRIES``); a
step that raises fails its run, once, with its message (``retry_exceptions=False``), and the
other runs go on.
"""

from __future__ import annotations

import collections
import hashlib
import os
import re
import socket
import tempfile
import time
from pathlib import Path, PurePosixPath
from typing import Callable

from dipa_cli import limits
from dipa_cli.artifacts import EVALUATIONS_DIR, METRICS_FILE, POLICIES_DIR
from dipa_cli.dataset import layout, manifest, paths
from dipa_cli.dataset.storage import Transaction, dumps_json, new_folder, reading, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.loop.plan import (
    STEPS,
    RunConfig,
    RunSpec,
    add_run_time,
    computes,
    evaluation_name,
    missing_steps,
    run_step,
)

STEP_CPUS = 1
"""CPUs a step uses: training and evaluation in the runner are single-threaded, and the same
thread count keeps the numbers equal to the local runner's."""
STEP_ENV = {**{name: str(STEP_CPUS) for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
            "CUDA_VISIBLE_DEVICES": ""}
"""Set in every task's worker process before numpy and torch load (Ray sets OMP_NUM_THREADS
from a task's CPUs only when it is unset). No GPU: a run's numbers must not depend on whether
the node that trained it had one (``TrainConfig.device`` is auto)."""
NODE_RETRIES = 3
"""Times Ray runs a step again when its node or worker process dies."""
_SET_FOLDER = re.compile(r"set-[0-9a-f]{16}")
_SEED_FOLDER = re.compile(r"seed-(\d+)")


def run_on_cluster(connection: tuple, plan: list[tuple[RunSpec, RunConfig]], out: Path, config: RunConfig,
                   report: Callable[[str], None]) -> tuple[dict, list[str], dict]:
    """Every missing step of ``plan`` as Ray tasks on the cluster of ``connection`` (``connect``);
    returns the seconds per step, the failed runs' messages and what the cluster did (CPUs, steps
    per node, bytes sent and returned)."""
    ray, connected_here = connection
    try:
        return _drive(ray, plan, out, config, report)
    finally:
        if connected_here:
            ray.shutdown()


def connect(cluster: str) -> tuple:
    """Ray, connected to the cluster ``--cluster`` names, and whether this call connected it; a
    cluster that is not there is refused in one line."""
    try:
        import ray
    except ImportError:
        raise DipaError("--cluster needs Ray: pip install 'dipa[ray]'") from None
    if ray.is_initialized():
        return ray, False
    address = "auto" if cluster == "ray" else cluster
    named = (os.environ.get("RAY_ADDRESS") or None) if address == "auto" else address
    where = named or "on this machine"
    advice = "start one with `ray start --head`, or name it with RAY_ADDRESS or --cluster ray://HOST:PORT"
    if named and named != "auto" and not _listening(named):
        raise DipaError(f"no Ray cluster reached at {where}: nothing answers there; {advice}")
    try:
        ray.init(address=address, log_to_driver=False, logging_level="warning")
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise DipaError(f"no Ray cluster reached ({where}): {' '.join(str(err).split())[:300]}; {advice}") from None
    return ray, True


def _listening(address: str) -> bool:
    """Whether something accepts connections at ``[ray://]HOST:PORT`` (Ray itself waits
    minutes for a cluster that is not there)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return True  # not a HOST:PORT: Ray's own message says what is wrong with it
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError:
        return False
    return True


def _drive(ray, plan, out: Path, config: RunConfig, report) -> tuple[dict, list[str], dict]:
    shared = config.shared_filesystem
    task = ray.remote(num_cpus=STEP_CPUS, max_retries=NODE_RETRIES, retry_exceptions=False)(
        execute_step_in_place if shared else execute_step).options(runtime_env={"env_vars": STEP_ENV})
    remaining = {run.name: collections.deque(missing_steps(run, run_config, out / run.name))
                 for run, run_config in plan}
    waiting = collections.deque(plan)
    in_flight: dict = {}
    seconds = {step: 0.0 for step in STEPS}
    sent = {step: 0 for step in STEPS}
    returned = {step: 0 for step in STEPS}
    steps_run = {step: 0 for step in STEPS}
    nodes: collections.Counter = collections.Counter()
    failures: list[str] = []
    cpus = _step_slots(ray)

    def submit(run: RunSpec, run_config: RunConfig) -> None:
        steps = remaining[run.name]
        while steps and not computes(run, steps[0][1]):
            k, step = steps.popleft()
            report(f"{run.name} iter {k} {step} (none for {run.method})")
        if not steps:
            return
        k, step = steps[0]
        root = out / run.name
        if shared:
            files = []
            ref = task.remote(run, run_config, str(root.resolve()), k, step)
        else:
            try:
                files = step_inputs(root, k, step)
            except DipaError as err:
                failures.append(f"{run.name}: {err}")
                return
            ref = task.remote(run, run_config, k, step, files)
        in_flight[ref] = (run, run_config, k, step, {rel for rel, _ in files})
        sent[step] += sum(len(data) for _, data in files)

    while waiting or in_flight:
        while waiting and len(in_flight) < _step_slots(ray):
            submit(*waiting.popleft())
        if not in_flight:
            continue
        done, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
        for ref in done:
            run, run_config, k, step, sent_files = in_flight.pop(ref)
            root = out / run.name
            try:
                result = ray.get(ref)
                _check_result(result, shared)
                if not shared:
                    returned[step] += sum(len(data) for _, data in result["files"])
                    land_step(root, run, run_config, k, step, result, sent_files)
            except ray.exceptions.RayTaskError as err:  # the step's own failure: not retried
                failures.append(f"{run.name}: {err.cause}")
                continue
            except ray.exceptions.RayError as err:  # e.g. its node died more often than Ray retries
                failures.append(f"{run.name}: iter {k} {step} failed in the cluster: {str(err).splitlines()[0]}")
                continue
            except DipaError as err:
                failures.append(f"{run.name}: {err}")
                continue
            remaining[run.name].popleft()
            seconds[step] += result["seconds"]
            steps_run[step] += 1
            add_run_time(root, step, result["seconds"])
            nodes[result["node"]] += 1
            report(f"{run.name} iter {k} {step} · " + ", ".join(f"{n} {c}" for n, c in sorted(nodes.items())))
            waiting.appendleft((run, run_config))  # finish started runs first, as a local worker does
    return seconds, failures, {"cluster": config.cluster, "shared_filesystem": shared, "workers": cpus,
                               "nodes": dict(sorted(nodes.items())), "steps_run": steps_run,
                               "bytes_sent": sent, "bytes_returned": returned}


def _step_slots(ray) -> int:
    """Steps the cluster runs at once now (nodes may join or leave during a study): more
    would only wait in Ray's queue with their input files held in memory."""
    return max(1, int(ray.cluster_resources().get("CPU", 0)) // STEP_CPUS)


# What travels ------------------------------------------------------------------------------

def _read_paths(root: Path, k: int, step: str) -> list[str]:
    """The files of the dataset at ``root`` that ``step`` of iteration ``k`` reads: its data and
    metadata (evaluation reads no frames) and, for the Σ update and evaluation, the iteration's
    checkpoints. The manifest stays: the node's copy needs none, its commits are the driver's."""
    if not (root / layout.INFO).exists():
        return []
    from dipa_cli.learning.checkpoints import policies_dir

    folders = [Path("meta")] + ([] if step == "evaluate" else [layout.DATA_DIR])
    if step in ("disturbance", "evaluate"):
        folders.append(policies_dir(root, k).relative_to(root))
    found = [rel for folder in folders for rel in manifest.files_under(root, folder)]
    return [rel for rel in found if manifest.is_covered(rel)]


def step_inputs(root: Path, k: int, step: str) -> list[tuple[str, bytes]]:
    """The (relative path, bytes) of every file ``step`` reads (``_read_paths``), as one commit
    left them."""
    if not (root / layout.INFO).exists():
        return []
    with reading(root):
        files = [(rel, paths.read_file(root / rel, limits.MAX_STEP_BYTES)) for rel in _read_paths(root, k, step)]
    if sum(len(data) for _, data in files) > limits.MAX_STEP_BYTES:
        raise DipaError(f"{root}: the files a {step} step reads exceed {limits.MAX_STEP_BYTES} bytes")
    return files


# On a node -----------------------------------------------------------------------------------

def _node_label() -> str:
    import ray

    return f"{socket.gethostname()}:{ray.get_runtime_context().get_node_id()[:6]}"


def _limit_threads() -> None:
    from dipa_cli.learning.threads import set_torch_threads

    set_torch_threads(STEP_CPUS)


def execute_step(run: RunSpec, config: RunConfig, k: int, step: str, files: list[tuple[str, bytes]]) -> dict:
    """Run one step on a copy of the files it reads in a temporary folder of this node; return
    the files it wrote or changed, those it deleted, its seconds and this node's name."""
    _limit_threads()
    with tempfile.TemporaryDirectory(prefix="dipa-step-") as tmp:
        root = Path(tmp) / run.name
        before = {}
        for rel, data in files:
            path = paths.inside(root, rel, "a step's input")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            before[rel] = hashlib.sha256(data).digest()
        started = time.perf_counter()
        run_step(run, config, root, k, step)
        seconds = time.perf_counter() - started
        written, present = [], set()
        for rel in manifest.files_under(root, Path(".")) if root.is_dir() else []:
            if rel in manifest.NOT_CONTENT or manifest.is_temporary(PurePosixPath(rel)):
                continue
            present.add(rel)
            data = (root / rel).read_bytes()
            if before.get(rel) != hashlib.sha256(data).digest():
                written.append((rel, data))
    return {"node": _node_label(), "seconds": seconds, "files": written, "deleted": sorted(set(before) - present)}


def execute_step_in_place(run: RunSpec, config: RunConfig, root: str, k: int, step: str) -> dict:
    """Run one step on the dataset at ``root``, a path every node shares."""
    _limit_threads()
    started = time.perf_counter()
    run_step(run, config, Path(root), k, step)
    return {"node": _node_label(), "seconds": time.perf_counter() - started}


# Back on the driver ----------------------------------------------------------------------------

def _check_result(result, shared: bool) -> None:
    """``result`` has the form ``execute_step`` gives; it came from another machine."""
    keys = {"node", "seconds"} | (set() if shared else {"files", "deleted"})
    if not (isinstance(result, dict) and set(result) == keys and isinstance(result["node"], str)
            and len(result["node"]) <= 255 and isinstance(result["seconds"], float) and result["seconds"] >= 0):
        raise DipaError("a node sent back something that is not a step's result; nothing of it was landed")
    if shared:
        return
    files, deleted = result["files"], result["deleted"]
    if not (isinstance(files, list) and isinstance(deleted, list) and len(files) + len(deleted) <= limits.MAX_STEP_FILES
            and all(isinstance(f, tuple) and len(f) == 2 and isinstance(f[0], str) and isinstance(f[1], bytes)
                    for f in files) and all(isinstance(rel, str) for rel in deleted)):
        raise DipaError(f"node {result['node']} sent back a malformed list of files; nothing of it was landed")
    if sum(len(data) for _, data in files) > limits.MAX_STEP_BYTES:
        raise DipaError(f"node {result['node']} sent back more than {limits.MAX_STEP_BYTES} bytes; "
                        f"nothing of it was landed")
    for rel, _ in files:
        paths.check_relative(rel, f"node {result['node']}'s result")
    for rel in deleted:
        paths.check_relative(rel, f"node {result['node']}'s result")


def land_step(root: Path, run: RunSpec, config: RunConfig, k: int, step: str, result: dict,
              sent_files: set[str]) -> None:
    """Put the files a step wrote on a node into the run's dataset at ``root``, committed as the
    step commits them; refuses, before writing anything, a file the step does not write."""
    node = result["node"]
    dataset, checkpoints, evaluations = {}, {}, {}
    set_prefix = f"{POLICIES_DIR.as_posix()}/iter-{k:03d}/"
    eval_names = {evaluation_name(k, decoding) for decoding in config.decodings}
    for rel, data in result["files"]:
        top = rel.split("/", 1)[0]
        if step in ("collect", "disturbance") and top in (layout.DATA_DIR.name, "meta"):
            dataset[rel] = data
        elif step == "train" and rel.startswith(set_prefix):
            checkpoints[rel.removeprefix(set_prefix)] = data
        elif step == "evaluate" and rel.startswith(f"{EVALUATIONS_DIR.as_posix()}/") and rel.count("/") == 3 \
                and rel.split("/")[2] in eval_names:
            evaluations[rel] = data
        else:
            raise DipaError(f"node {node} sent back {rel}, which a {step} step does not write; "
                            f"nothing of it was landed")
    deleted = result["deleted"]
    for rel in deleted:
        if rel not in sent_files or not re.fullmatch(r"(data|meta/episodes)/chunk-\d{3,}/file-\d{3,}\.parquet", rel):
            raise DipaError(f"node {node} deleted {rel}, which a {step} step does not delete; nothing was landed")
    if dataset or deleted:
        _land_dataset_files(root, dataset, deleted)
    if step == "train":
        _land_checkpoint_set(root, run, k, checkpoints, node)
    if evaluations:
        _land_evaluations(root, evaluations)


def _commit(root: Path, files: dict[str, bytes], deleted: list[str]) -> None:
    tx = Transaction(root)
    try:
        # info.json last: it marks a dataset, as in every commit
        for rel in sorted(files, key=lambda rel: rel == layout.INFO.as_posix()):
            tx.stage_bytes(Path(rel), files[rel])
        for rel in deleted:
            tx.stage_delete(Path(rel))
    except BaseException:
        tx.abort()
        raise
    tx.commit()


def _land_dataset_files(root: Path, files: dict[str, bytes], deleted: list[str]) -> None:
    """One commit of data and metadata files; a run's first collection builds its dataset
    beside ``root`` and renames it into place."""
    from dipa_cli.dataset import DipaDataset

    if (root / layout.INFO).exists():
        with DipaDataset.open(root, write=True):
            _commit(root, files, deleted)
        return
    if layout.INFO.as_posix() not in files:
        raise DipaError(f"{root} is not a dataset yet and the files sent back make none (no meta/info.json)")
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise DipaError(f"{root} holds files but no dataset; move it aside to run again")
    with new_folder(root) as staging:
        _commit(staging, files, deleted)
        DipaDataset.open(staging)  # refused unless it is a dataset: then nothing is renamed into place


def _land_checkpoint_set(root: Path, run: RunSpec, k: int, files: dict[str, bytes], node: str) -> None:
    """Iteration k's checkpoint set of the run's seed, published as training publishes one."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.checkpoints import CURRENT_FILE, new_set, policies_dir
    from dipa_cli.loop.steps import sweep_leftovers

    members = {}
    for rel, data in files.items():
        if rel == CURRENT_FILE:  # the driver's own switch replaces the node's
            continue
        parts = rel.split("/")
        seed = _SEED_FOLDER.fullmatch(parts[1]) if len(parts) >= 3 else None
        if not (_SET_FOLDER.fullmatch(parts[0]) and seed and int(seed.group(1)) == run.seed):
            raise DipaError(f"node {node} sent back {rel} in iteration {k}'s checkpoints, not a file of "
                            f"seed {run.seed}'s checkpoint; nothing of it was landed")
        members["/".join(parts[2:])] = data
    if not members:
        raise DipaError(f"node {node} sent back no checkpoint for iteration {k}; nothing was landed")
    with DipaDataset.open(root, write=True) as ds:
        sweep_leftovers(ds)
        with new_set(root, k) as staged:
            seed_dir = staged.seed_dir(run.seed)
            for rel, data in members.items():
                path = paths.inside(seed_dir, rel, "a checkpoint")
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
        ds.record_artifacts(policies_dir(root, k))


def _land_evaluations(root: Path, files: dict[str, bytes]) -> None:
    """Each evaluation's files, its ``metrics.json`` (which marks it done) last, naming the
    dataset where it is stored, as an evaluation there would."""
    for rel in sorted(files, key=lambda rel: rel.endswith(f"/{METRICS_FILE}")):
        data = files[rel]
        path = paths.inside(root, rel, "an evaluation")
        if path.name == METRICS_FILE:
            metrics = paths.loads_json(data, path)
            if not isinstance(metrics, dict) or "dataset" not in metrics:
                raise DipaError(f"{path} sent back is not an evaluation's metrics; nothing more was landed")
            data = dumps_json({**metrics, "dataset": str(root)})
        write_bytes_atomic(path, data)
