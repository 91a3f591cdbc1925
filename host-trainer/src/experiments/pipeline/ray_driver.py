"""Run a host-trainer pipeline's stage graph as Ray tasks.

`host-trainer pipeline --executor ray` writes the graph (dag.json) and this file, and runs
`python driver.py dag.json`. Every stage becomes one Ray task that declares its CPUs, waits for
the stages it needs and runs the stage's own host-trainer command line in the pipeline's working
directory, its output going to the stage's log file. The driver prints the graph's progress to
stderr and writes its result (ok, per stage the wall time and the attempts, or the first error)
to the graph's result file. It uses Ray's public API only.

Fault injection, for testing the retries: with ADVEX_RAY_KILL_WORKER="STAGE_ID PATH" in the
driver's environment, the worker running STAGE_ID kills itself (SIGKILL) on its first attempt as
soon as a file matches PATH (a glob, relative to the stage's working directory), or when the
stage process ends with a match: a fast stage may write and rotate its checkpoints between two
looks, and the kill must happen all the same.

Retries: a task whose worker dies (or whose stage process is killed by a signal) is run again,
up to max_retries times; the stage resumes from its run directory's checkpoints. A stage that
exits with an error is not retried (the stages are deterministic): the driver cancels the rest
and reports the stage, its exit status and the end of its log. Finished stages stay on disk.
"""

import ctypes
import glob
import json
import os
import signal
import subprocess
import sys
import time

# The driver reports the first failed stage itself and cancels the rest; Ray's warnings about the
# errors of those it never fetched would only repeat it.
os.environ.setdefault("RAY_IGNORE_UNHANDLED_ERRORS", "1")

import ray  # noqa: E402


class StageFailed(Exception):
    """The stage's process exited with an error status."""


class StageKilled(Exception):
    """The stage's process was killed by a signal: retried like a dead worker."""


def die_with_parent():
    """Runs in the stage's process before exec: when the worker that waits for it dies, so does
    the stage, so a retried stage never races a stale copy of itself."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def log_tail(path, lines=15):
    try:
        with open(path, "rb") as log:
            log.seek(0, os.SEEK_END)
            log.seek(max(0, log.tell() - 8192))
            text = log.read().decode("utf-8", "replace")
    except OSError as e:
        return f"(its log {path} cannot be read: {e})"
    return "\n".join(text.splitlines()[-lines:])


@ray.remote(num_cpus=0)
class Tracker:
    """Which stages have started, how often, and when they last started."""

    def __init__(self):
        self.starts = {}

    def started(self, stage_id):
        count, _ = self.starts.get(stage_id, (0, 0.0))
        self.starts[stage_id] = (count + 1, time.time())
        return count + 1

    def snapshot(self):
        return dict(self.starts)


@ray.remote
def run_stage(stage, tracker, *_needs):
    attempt = ray.get(tracker.started.remote(stage["id"]))
    os.makedirs(os.path.dirname(stage["log"]), exist_ok=True)
    started = time.time()
    with open(stage["log"], "ab") as log:
        log.write(f"== {stage['id']} on {os.uname().nodename}: {' '.join(stage['argv'])}\n".encode())
        log.flush()
        child = subprocess.Popen(
            stage["argv"],
            cwd=stage["cwd"],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=die_with_parent,
        )
        kill_when = stage.get("kill_worker_when")
        if kill_when is not None and attempt == 1:
            pattern = os.path.join(stage["cwd"], kill_when)
            while child.poll() is None:
                if glob.glob(pattern):
                    os.kill(os.getpid(), signal.SIGKILL)
                time.sleep(0.005)
            if glob.glob(pattern):
                os.kill(os.getpid(), signal.SIGKILL)
        status = child.wait()
    seconds = time.time() - started
    if status < 0:
        raise StageKilled(f"{stage['id']} was killed by signal {-status} after {seconds:.1f} s")
    if status != 0:
        raise StageFailed(
            f"stage {stage['id']} failed (exit status {status}) after {seconds:.1f} s; "
            f"the end of its log {stage['log']}:\n{log_tail(stage['log'])}"
        )
    return {"id": stage["id"], "seconds": seconds}


def minutes(seconds):
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s"


class Progress:
    """Stages done / running / waiting, and an estimate of the time left from the durations of
    the finished stages of the same kind."""

    def __init__(self, stages, cpus):
        self.stages = {s["id"]: s for s in stages}
        self.cpus = max(1.0, cpus)
        self.done = {}
        self.started = time.time()
        self.last_line = 0.0

    def left(self, starts):
        if not self.done:
            return None
        by_kind = {}
        for stage_id, seconds in self.done.items():
            by_kind.setdefault(self.stages[stage_id]["stage"], []).append(seconds)
        overall = sum(self.done.values()) / len(self.done)
        now, work = time.time(), 0.0
        for stage_id, stage in self.stages.items():
            if stage_id in self.done:
                continue
            same = by_kind.get(stage["stage"])
            estimate = sum(same) / len(same) if same else overall
            if stage_id in starts:
                estimate = max(0.0, estimate - (now - starts[stage_id][1]))
            work += estimate
        return work / self.cpus

    def show(self, tracker, event=None, force=False):
        now = time.time()
        if not force and event is None and now - self.last_line < 30:
            return
        self.last_line = now
        starts = ray.get(tracker.snapshot.remote())
        # Running: the stages whose needs are done, as many as the cluster's CPUs hold (a task
        # that just became ready may not have told the tracker yet).
        ready = [
            s for s_id, s in self.stages.items()
            if s_id not in self.done and all(n in self.done for n in s["needs"])
        ]
        slots = int(self.cpus // max(1, max((s["cpus"] for s in ready), default=1)))
        running = min(len(ready), max(1, slots))
        waiting = len(self.stages) - len(self.done) - running
        left = self.left(starts)
        eta = f"about {minutes(left)} left" if left is not None else "time left unknown yet"
        line = (
            f"ray: {len(self.done)}/{len(self.stages)} stages done, {running} running, {waiting} waiting; "
            f"{minutes(now - self.started)} elapsed, {eta}"
        )
        if event:
            line += f" ({event})"
        print(line, file=sys.stderr, flush=True)


def write_result(path, result):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, path)


def describe(error, stage_id):
    cause = getattr(error, "cause", None)
    if isinstance(cause, (StageFailed, StageKilled)):
        return str(cause)
    if isinstance(error, ray.exceptions.WorkerCrashedError):
        return f"the worker running stage {stage_id} died, and so did every retry"
    return f"stage {stage_id}: {type(error).__name__}: {error}"


def main():
    if len(sys.argv) != 2:
        print("usage: driver.py DAG.json (written by host-trainer pipeline --executor ray)", file=sys.stderr)
        return 2
    with open(sys.argv[1]) as f:
        dag = json.load(f)
    result_path = dag["result"]
    fault = os.environ.get("ADVEX_RAY_KILL_WORKER")
    if fault:
        stage_id, _, path = fault.partition(" ")
        if not path or all(s["id"] != stage_id for s in dag["stages"]):
            error = f"ADVEX_RAY_KILL_WORKER: expected 'STAGE_ID PATH' naming a stage, got {fault!r}"
            write_result(result_path, {"ok": False, "error": error})
            return 2
        for stage in dag["stages"]:
            if stage["id"] == stage_id:
                stage["kill_worker_when"] = path
    if dag["address"]:
        # A cluster that `ray start` began while a token file existed requires the token, but a
        # client sends it only in token mode: take that mode when a token is at hand.
        token_file = os.environ.get("RAY_AUTH_TOKEN_PATH", os.path.expanduser("~/.ray/auth_token"))
        if "RAY_AUTH_MODE" not in os.environ and ("RAY_AUTH_TOKEN" in os.environ or os.path.exists(token_file)):
            os.environ["RAY_AUTH_MODE"] = "token"
        ray.init(address=dag["address"], log_to_driver=False, logging_level="WARNING")
    else:
        ray.init(log_to_driver=False, logging_level="WARNING", include_dashboard=False)
    tracker = Tracker.remote()
    refs, pending = {}, {}
    # The graph lists every stage after what it needs, so each need's task already exists.
    for stage in dag["stages"]:
        task = run_stage.options(
            num_cpus=stage["cpus"],
            max_retries=dag["max_retries"],
            retry_exceptions=[StageKilled],
            name=stage["id"],
        )
        refs[stage["id"]] = task.remote(stage, tracker, *[refs[n] for n in stage["needs"]])
        pending[refs[stage["id"]]] = stage["id"]
    progress = Progress(dag["stages"], ray.cluster_resources().get("CPU", 1.0))
    progress.show(tracker, force=True)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=5.0)
            for ref in ready:
                stage_id = pending.pop(ref)
                try:
                    done = ray.get(ref)
                except ray.exceptions.RayError as error:
                    for other in pending:
                        ray.cancel(other, force=True)
                    message = describe(error, stage_id)
                    write_result(result_path, {"ok": False, "error": message})
                    print(f"ray: {message}", file=sys.stderr, flush=True)
                    return 1
                progress.done[stage_id] = done["seconds"]
                progress.show(tracker, event=f"{stage_id} took {done['seconds']:.1f} s")
            progress.show(tracker)
    except KeyboardInterrupt:
        for other in pending:
            ray.cancel(other, force=True)
        write_result(result_path, {"ok": False, "error": "interrupted"})
        return 130
    starts = ray.get(tracker.snapshot.remote())
    stages = [
        {
            "id": s["id"],
            "seed": s["seed"],
            "stage": s["stage"],
            "seconds": progress.done[s["id"]],
            "attempts": starts.get(s["id"], (1, 0.0))[0],
        }
        for s in dag["stages"]
    ]
    write_result(result_path, {"ok": True, "stages": stages, "wall_s": time.time() - progress.started})
    return 0


if __name__ == "__main__":
    sys.exit(main())
