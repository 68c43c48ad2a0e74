"""sweep.py: the command matrix of one of the paper's experiments, printed, run locally, or as a Slurm array.

Kim et al., "Sample-Efficient and Safe Deep Reinforcement Learning via Reset Deep Ensemble Agents",
NeurIPS 2023, Sec. 4-5: every task of a suite x the methods X, SR+X, RDE+X x the replay ratios x
five seeds. Each run gets a fixed folder, <root>/<suite>/<env>/<method>_rr<RR>/seed<S>, passed to the
script as --log-dir, so that a sweep started again skips what is complete and reruns what was cut off.

    python sweep.py --suite dmc                                   # print the 135 commands of Fig. 2a
    python sweep.py --suite minigrid --run --workers 2            # run them here, 2 at a time
    python sweep.py --suite atari --slurm atari.sbatch --partition gpu --gpus 1 --time 12:00:00
    python sweep.py --suite dmc --envs Pendulum-v1 --seeds 1 2 --run -- --total-timesteps 20000
Arguments after `--` are passed on to every run's script.
"""
import argparse
import fcntl
import importlib
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)  # the scripts, whose arguments() say what a command's settings are (changed_settings)

# The suites of the paper: script, tasks and replay ratios.
SUITES = {
    "dmc": {"script": "rde_sac.py", "base": "SAC", "rrs": [1, 2, 4],  # Table 5, Fig. 2a
            "envs": ["acrobot-swingup", "cheetah-run", "finger-turn_hard", "fish-swim", "hopper-hop",
                     "humanoid-run", "quadruped-run", "swimmer-swimmer15", "walker-run"]},
    "atari": {"script": "rde_dqn.py", "base": "DQN", "rrs": [1, 2, 4],  # the 26 games of Atari-100k, Fig. 2b
              "envs": ["Alien", "Amidar", "Assault", "Asterix", "BankHeist", "BattleZone", "Boxing", "Breakout",
                       "ChopperCommand", "CrazyClimber", "DemonAttack", "Freeway", "Frostbite", "Gopher", "Hero",
                       "Jamesbond", "Kangaroo", "Krull", "KungFuMaster", "MsPacman", "Pong", "PrivateEye", "Qbert",
                       "RoadRunner", "Seaquest", "UpNDown"]},
    "minigrid": {"script": "rde_dqn.py", "base": "DQN", "rrs": [0.5, 1, 2],  # Table 8, Fig. 2c
                 "envs": ["MiniGrid-GoToDoor-8x8-v0", "MiniGrid-LavaCrossingS9N1-v0", "MiniGrid-SimpleCrossingS9N1-v0",
                          "MiniGrid-FourRooms-v0", "MiniGrid-LavaGapS7-v0"]},
    # Sec. 5, Fig. 6: Safety Gym's PointGoal, PointButton and CarGoal, on the safety stack (setup_safety.sh:
    # Python 3.10 with Safety-Gymnasium), whose interpreter the runs use. Table 9 gives no replay ratio: 1.
    "safe": {"script": "rde_wcsac.py", "base": "WCSAC", "rrs": [1], "python": ".venv-safety/bin/python",
             "envs": ["SafetyPointGoal1-v0", "SafetyPointButton1-v0", "SafetyCarGoal1-v0"]},
}


def method_flags(method, rde_members, reset_interval=None):
    """Sec. 4.1's three methods as flags of every script: X has one member and no resets, SR+X one
    member with resets, RDE+X N members with resets; T_reset is the script's (per task, from the
    paper's tables) unless given, and the same for SR+X and RDE+X (Sec. 4.1: each member is reset as
    often as SR's one agent)."""
    resets = [] if reset_interval is None else ["--reset-interval", str(reset_interval)]
    return {"X": ["--num-members", "1", "--reset-interval", "0"], "SR+X": ["--num-members", "1", *resets],
            "RDE+X": ["--num-members", str(rde_members), *resets]}[method]


def method_name(method, base):
    return base if method == "X" else method.replace("X", base)


def parse_methods(names, base):
    """X, SR+X, RDE+X, or with the base algorithm spelled out (SAC, SR+SAC, RDE+SAC), any case."""
    known = {}
    for m in ["X", "SR+X", "RDE+X"]:
        known[m.lower()] = known[method_name(m, base).lower()] = m
    known.update({"base": "X", "sr": "SR+X", "rde": "RDE+X"})
    out = []
    for name in (n for arg in names for n in arg.split(",") if n):
        if name.lower() not in known:
            raise ValueError(f"unknown method '{name}'; methods: X, SR+X, RDE+X (or {base}, SR+{base}, RDE+{base})")
        out.append(known[name.lower()])
    return list(dict.fromkeys(out))


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit status 2 (argparse's)
        self.exit(2, f"{self.prog}: error: {message}\n")


def parse_args(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = Parser(prog="sweep.py", description=__doc__.split("\n\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--suite", choices=sorted(SUITES), help="the experiment: its script, tasks and replay ratios")
    p.add_argument("--envs", nargs="+", default=None,
                   help="tasks (default: the suite's); any name the suite's script accepts, e.g. Pendulum-v1")
    p.add_argument("--methods", nargs="+", default=["X", "SR+X", "RDE+X"], help="X, SR+X, RDE+X (or SAC, SR+SAC, ...)")
    p.add_argument("--replay-ratios", nargs="+", type=float, default=None, help="default: the suite's")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5], help="seeds (the paper: 5)")
    p.add_argument("--rde-members", type=int, default=2, help="N of RDE+X (Tables 4, 7, 9: 2)")
    p.add_argument("--reset-interval", type=int, default=None,
                   help="T_reset (gradient steps) of SR+X and RDE+X; X never resets (default: the script's, per task)")
    p.add_argument("--root", default="runs", help="folder the run folders go under")
    p.add_argument("--python", default=None, help="interpreter in the commands (default: the suite's, "
                   ".venv-safety/bin/python for safe; else python, and for local runs the one running sweep.py)")
    g = p.add_argument_group("what to do (default: print the commands)")
    g.add_argument("--run", action="store_true", help="run the commands here, skipping complete runs")
    g.add_argument("--workers", type=int, default=1, help="runs at a time with --run")
    g.add_argument("--slurm", metavar="FILE", default=None, help="write a Slurm array job script, one task per run")
    g.add_argument("--state", metavar="RUN_DIR", default=None, help="print complete, resumable, interrupted, running "
                                                                     "or absent")
    g.add_argument("--prepare", nargs=2, metavar=("RUN_DIR", "COMMAND"), default=None,
                   help="do what --run does first with one run (say it on stderr), print skip, resume, run or running "
                        "(used by the Slurm script)")
    g.add_argument("--move-aside", metavar="RUN_DIR", default=None, help="move an interrupted run folder aside, "
                                                                          "print where (used by older Slurm scripts)")
    g = p.add_argument_group("Slurm resources (with --slurm)")
    g.add_argument("--partition", default=None, help="partition (default: the cluster's)")
    g.add_argument("--time", default="24:00:00", help="time limit of one run")
    g.add_argument("--signal-before", type=int, default=600, help="seconds before the time limit at which a task's "
                   "run is told to stop (SIGTERM), for the task to requeue and resume it; more than an episode takes")
    g.add_argument("--cpus", type=int, default=2, help="CPUs of one run")
    g.add_argument("--gpus", type=int, default=0, help="GPUs of one run")
    g.add_argument("--mem", default="16G", help="memory of one run")
    g.add_argument("--max-parallel", type=int, default=None, help="at most this many array tasks at once")
    g.add_argument("--job-name", default=None, help="default: rde-<suite>")
    args = p.parse_args(argv)
    args.extra, args.command_line = extra, ["python", "sweep.py", *argv, *(["--", *extra] if extra else [])]
    if args.state or args.move_aside or args.prepare:
        return args
    if args.suite is None:
        p.error("--suite is required (dmc, atari, minigrid or safe)")
    suite = SUITES[args.suite]
    try:
        args.methods = parse_methods(args.methods, suite["base"])
    except ValueError as e:
        p.error(str(e))
    args.envs = args.envs or suite["envs"]
    args.replay_ratios = args.replay_ratios or suite["rrs"]
    if any(rr <= 0 for rr in args.replay_ratios):
        p.error("--replay-ratios must be > 0")
    if args.workers < 1 or args.rde_members < 2 or (args.reset_interval is not None and args.reset_interval < 1):
        p.error("need --workers >= 1, --rde-members >= 2 and --reset-interval >= 1")
    if not 1 <= args.signal_before <= 65535:  # Slurm's range
        p.error(f"--signal-before must be 1 to 65535 seconds, got {args.signal_before}")
    for flag, ours in [("--num-members", "--methods and --rde-members"), ("--reset-interval", "--reset-interval")]:
        if any(a == flag or a.startswith(flag + "=") for a in extra):
            p.error(f"{flag} after '--' would change the methods themselves; use sweep.py's {ours}")
    if args.run and args.slurm:
        p.error("choose one of --run and --slurm")
    if args.run and not args.python and "python" in suite and not os.path.exists(interpreter(args, None)):
        p.error(f"the {args.suite} suite runs on the safety stack, {interpreter(args, None)}, which is not there: "
                f"bash setup_safety.sh first (or --python PATH)")
    return args


# ---------------------------------------------------------------------------------------------
# The matrix: one entry per (task, replay ratio, method, seed), with its fixed run folder.
# ---------------------------------------------------------------------------------------------
def rr_text(rr):
    return f"{rr:g}"


def run_dir(root, suite, env, method, rr, seed):
    return os.path.join(root, suite, env.replace("/", "_"), f"{method}_rr{rr_text(rr)}", f"seed{seed}")


def interpreter(args, default):
    """--python, else the suite's own (safe: the safety stack's, in the repository), else `default`."""
    if args.python:
        return args.python
    own = SUITES[args.suite].get("python")
    return os.path.relpath(os.path.join(HERE, own)) if own else default


def matrix(args, python="python"):
    """[(run folder, argv)] in the order task, replay ratio, method, seed (the Slurm array's order); `python` is
    the interpreter where neither --python nor the suite names one."""
    suite = SUITES[args.suite]
    script = os.path.relpath(os.path.join(HERE, suite["script"]))
    python = interpreter(args, python)
    runs = []
    for env in args.envs:
        for rr in args.replay_ratios:
            for method in args.methods:
                for seed in args.seeds:
                    folder = run_dir(args.root, args.suite, env, method_name(method, suite["base"]), rr, seed)
                    argv = [python, script, "--env", env, "--seed", str(seed), "--replay-ratio", rr_text(rr),
                            *method_flags(method, args.rde_members, args.reset_interval), "--log-dir", folder,
                            "--no-progress-bar",
                            *args.extra]
                    runs.append((folder, argv))
    return runs


def run_state(folder):
    """'complete' when evals.csv has a row at global_step == total_timesteps (from config.json): the
    scripts always evaluate at their last step, so only a run that finished has it. 'resumable' when the
    folder exists without that row but holds a checkpoint (the scripts' --resume continues it),
    'interrupted' when it has none (killed or failed), 'running' while a run holds the folder's lock (the
    scripts lock their folder for as long as they run), 'absent' when it does not exist."""
    if not os.path.exists(folder):
        return "absent"
    if in_use(folder):
        return "running"
    unfinished = "resumable" if os.path.exists(os.path.join(folder, "checkpoint.pt")) else "interrupted"
    try:
        with open(os.path.join(folder, "config.json")) as f:
            total = int(json.load(f)["total_timesteps"])
        with open(os.path.join(folder, "evals.csv")) as f:
            header = f.readline().strip().split(",")
            col = header.index("global_step")
            steps = [line.split(",")[col] for line in f if line.strip()]
        return "complete" if any(s and float(s) == total for s in steps) else unfinished
    except (OSError, ValueError, KeyError, IndexError):
        return unfinished


def in_use(folder):
    """Whether a live process holds the run folder's lock (taken by the scripts' claim_run_dir)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


# What may differ between a run's config.json and the command without changing the run: where it logs and shows.
NOT_SETTINGS = {"log_dir", "progress_bar", "cuda", "overwrite", "resume", "tensorboard", "threads"}


def changed_settings(folder, argv):
    """[(setting, in the run's config.json, in the command)] for every setting the command `argv` would run with
    otherwise than the run in `folder` did, as the script's own arguments() parses the command (the suites'
    scripts, beside this file); settings the script leaves to the task (None), and those older than the run's
    config.json, are not compared."""
    script = os.path.abspath(argv[1])
    if os.path.dirname(script) != HERE:
        return []
    try:
        with open(os.path.join(folder, "config.json")) as f:
            config = json.load(f)
        wanted = vars(importlib.import_module(os.path.basename(script)[:-3]).arguments().parse_args(argv[2:]))
    except (OSError, ValueError, SystemExit, ImportError):
        return []  # a run killed before its config.json; a command the script refuses or this python cannot import
        # (the run will say why)

    def same(a, b):
        if isinstance(a, (int, float)) and isinstance(b, (int, float)):
            return math.isclose(a, b, rel_tol=1e-9)
        return a == b
    return [(k, config.get(k), v) for k, v in wanted.items()
            if k not in NOT_SETTINGS and k in config and v is not None and not same(config[k], v)]


def resume_argv(folder, argv):
    """The command that continues a run from its checkpoint: the same python and script, --resume."""
    return [*argv[:2], "--resume", folder, "--no-progress-bar"]


def move_aside(folder):
    """An interrupted run is not deleted: it moves to <folder>.interrupted-<k>, the first k free, where
    report.py (which leaves out incomplete runs) will not count it."""
    k = 1
    while os.path.exists(f"{folder}.interrupted-{k}"):
        k += 1
    os.rename(folder, f"{folder}.interrupted-{k}")
    return f"{folder}.interrupted-{k}"


def prepare(folder, argv):
    """What --run and each Slurm task do first with the run in `folder` of command `argv`: returns what to do and the
    line that says so (or None). 'skip' a complete run of the command's settings, 'resume' an interrupted one with a
    checkpoint, 'running' one that another process holds; 'run' the rest, after moving aside a folder of other
    settings (complete or not) or an interrupted one without a checkpoint."""
    state = run_state(folder)
    if state == "running":
        return "running", f"still running in another process (an earlier sweep's?), left alone: {folder}"
    changed = changed_settings(folder, argv) if state in ("complete", "resumable") else []
    if changed:
        return "run", (f"run of other settings ({', '.join(f'{k} {a} -> {b}' for k, a, b in changed)}), moved aside "
                       f"to {move_aside(folder)}; rerunning: {folder}")
    if state == "complete":
        return "skip", f"skip (complete): {folder}"
    if state == "resumable":
        return "resume", f"interrupted, resuming from its checkpoint: {folder}"
    if state == "interrupted":
        return "run", f"interrupted, moved aside to {move_aside(folder)}; rerunning: {folder}"
    return "run", None


# ---------------------------------------------------------------------------------------------
# Running: locally with K workers, or as a Slurm array.
# ---------------------------------------------------------------------------------------------
def tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return "".join(f.readlines()[-lines:])
    except OSError:
        return ""


def run_local(runs, workers):
    """Skip complete runs, resume those with a checkpoint, move other interrupted ones aside and rerun them,
    start the rest, K at a time (prepare). Each run's stdout and stderr go to <run folder>/sweep.log (appended on a
    resume). SIGTERM or SIGINT goes on to the runs, which stop at a checkpoint (a second one kills them); no run
    starts after it, and once they have exited sweep.py ends by the same signal. Returns the number of failed
    runs."""
    todo, running = [], []
    for folder, argv in runs:
        action, line = prepare(folder, argv)
        if line:
            print(line, flush=True)
        if action == "running":
            running.append(folder)
        elif action != "skip":
            todo.append((folder, resume_argv(folder, argv) if action == "resume" else argv))
    print(f"{len(runs)} runs: {len(runs) - len(todo) - len(running)} complete, {len(running)} running elsewhere, "
          f"{len(todo)} to run, {workers} at a time", flush=True)
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // workers)))  # no oversubscription
    # glibc keeps freed blocks under 32 MiB instead of faulting them back in at every update (docs/speed.md)
    env.setdefault("MALLOC_MMAP_THRESHOLD_", "33554432")
    env.setdefault("MALLOC_TRIM_THRESHOLD_", "268435456")
    # re-entrant: the handler runs in the main thread, which holds the lock only in the handler, and a second
    # signal may come while the first is handled
    lock, done, failed, children, signals = threading.RLock(), [0], [], {}, []

    def stop(signum, frame):
        with lock:
            signals.append(signum)
            for child in children.values():
                if len(signals) == 1:
                    child.send_signal(signum)
                else:
                    child.kill()
            print(f"sweep.py: {signal.Signals(signum).name}: " + (
                "passed on to the runs; waiting for them to stop at a checkpoint (a second signal kills them)"
                if len(signals) == 1 else "runs killed"), flush=True)

    def one(item):
        folder, argv = item
        log = os.path.join(folder, "sweep.log")
        start = time.time()
        with lock:  # a run starts before a signal is handled or not at all
            if signals:
                return
            os.makedirs(folder, exist_ok=True)
            with open(log, "a" if "--resume" in argv else "w") as f:
                # its own session: a Ctrl-C reaches each run once, through sweep.py
                child = children[folder] = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env,
                                                            cwd=os.getcwd(), start_new_session=True)
        rc = child.wait()
        with lock:
            done[0] += 1
            head = f"[{done[0]}/{len(todo)}] {folder} ({time.time() - start:.0f} s)"
            if rc == 0 and run_state(folder) == "complete":
                print(f"{head}: done", flush=True)
            elif signals:
                print(f"{head}: stopped by {signal.Signals(signals[0]).name}, exit status {rc}, "
                      f"{run_state(folder)}", flush=True)
            else:
                failed.append(folder)
                why = f"exit status {rc}" if rc else "exit status 0 but no final evaluation in evals.csv"
                print(f"{head}: FAILED, {why}\n  command: {shlex.join(argv)}\n  last lines of {log}:\n"
                      + "".join(f"    {line}\n" for line in tail(log).splitlines()), flush=True)

    handlers = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, todo))
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    if signals:
        states = [run_state(folder) for folder, _ in todo]
        print(f"sweep.py: stopped by {signal.Signals(signals[0]).name}: {len(children)} of {len(todo)} runs "
              f"started, {states.count('complete')} complete, {states.count('resumable')} resumable, "
              f"{states.count('interrupted')} interrupted; sweep.py --run again goes on from there", file=sys.stderr,
              flush=True)
        signal.signal(signals[0], signal.SIG_DFL)  # ended by the signal itself, so that a shell script running
        os.kill(os.getpid(), signals[0])           # sweep.py stops too (as it does after a KeyboardInterrupt)
        sys.exit(128 + signals[0])
    if failed:
        print(f"{len(failed)} of {len(todo)} runs FAILED: {', '.join(failed)}", file=sys.stderr, flush=True)
    if running:
        print(f"{len(running)} runs still running elsewhere were left alone: {', '.join(running)}", file=sys.stderr,
              flush=True)
    return len(failed) + len(running)


def slurm_script(args, runs, python):
    """One array task per run: task i does with run i what --run does (prepare: skip it if complete with the
    command's settings, resume it from its checkpoint, move aside an interrupted folder or one of other settings),
    then runs it in the background, so that bash, waiting, can take a signal and pass it on as SIGTERM: USR1, which
    Slurm sends --signal-before seconds before the time limit (#SBATCH --signal), or TERM (scancel, preemption).
    After USR1 a task whose run wrote a new checkpoint is requeued and goes on from it. SWEEP_RUNNER (unset: the
    command runs) is given the command instead, so that `SWEEP_RUNNER=echo SLURM_ARRAY_TASK_ID=3 bash FILE` shows
    what task 3 would run."""
    name = args.job_name or f"rde-{args.suite}"
    logs = os.path.abspath(os.path.join(args.root, "slurm"))  # Slurm opens it before the script's cd
    os.makedirs(logs, exist_ok=True)  # and fails the task if the folder does not exist
    lines = ["#!/bin/bash",
             f"# {len(runs)} runs of the {args.suite} suite, written by: {shlex.join(args.command_line)}",
             f"# Submit with: sbatch {args.slurm}",
             f"#SBATCH --job-name={name}",
             f"#SBATCH --array=0-{len(runs) - 1}" + (f"%{args.max_parallel}" if args.max_parallel else ""),
             f"#SBATCH --time={args.time}", f"#SBATCH --cpus-per-task={args.cpus}", f"#SBATCH --mem={args.mem}",
             f"#SBATCH --output={logs}/{name}_%A_%a.out", f"#SBATCH --signal=B:USR1@{args.signal_before}",
             "#SBATCH --requeue", "#SBATCH --open-mode=append"]  # a requeued task's log goes on in the same file
    if args.partition:
        lines.append(f"#SBATCH --partition={args.partition}")
    if args.gpus:
        lines.append(f"#SBATCH --gpus={args.gpus}")
    lines += ["set -euo pipefail", f"cd {shlex.quote(os.getcwd())}",
              'export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"',
              "export MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=268435456", "RUN_DIRS=("]
    lines += [f"  {shlex.quote(folder)}" for folder, _ in runs] + [")", "COMMANDS=("]
    lines += [f"  {shlex.quote(shlex.join(argv))}" for _, argv in runs] + [")", "RESUME_COMMANDS=("]
    lines += [f"  {shlex.quote(shlex.join(resume_argv(folder, argv)))}" for folder, argv in runs] + [")"]
    sweep = f"{python} {shlex.quote(os.path.relpath(os.path.join(HERE, 'sweep.py')))}"
    lines += [
        'i="${SLURM_ARRAY_TASK_ID:?submit with sbatch (or set SLURM_ARRAY_TASK_ID)}"',
        'run_dir="${RUN_DIRS[$i]}"',
        "# what sweep.py --run does first: skip, resume, or move aside (it says which) and run",
        f'todo="$({sweep} --prepare "$run_dir" "${{COMMANDS[$i]}}")"',
        'if [ "$todo" = skip ]; then exit 0; fi',
        'if [ "$todo" = running ]; then exit 1; fi',
        'if [ "$todo" = resume ]; then command="${RESUME_COMMANDS[$i]}"; echo "task $i resumes: $command"',
        'else mkdir -p "$run_dir"; command="${COMMANDS[$i]}"; echo "task $i: $command"; fi',
        'if [ -n "${SWEEP_RUNNER:-}" ]; then $SWEEP_RUNNER "$command"; exit; fi',
        "# The run in the background, so that bash, waiting, takes a signal and passes it on as SIGTERM, on which the",
        "# run stops at a checkpoint: USR1, sent --signal-before seconds before the time limit, or TERM (scancel).",
        'checkpoint() { stat -c %Y "$run_dir/checkpoint.pt" 2>/dev/null || true; }',
        'before="$(checkpoint)" signal=""',
        'eval "exec $command" &',
        "child=$!",
        """trap 'signal=USR1; echo "the time limit is near: SIGTERM passed on"; kill -TERM $child || true' USR1""",
        """trap 'signal=TERM; echo "SIGTERM passed on"; kill -TERM $child || true' TERM""",
        "rc=0; wait $child || rc=$?",
        'if [ -n "$signal" ]; then rc=0; wait $child || rc=$?; fi  # while the run stops at a checkpoint',
        "# After USR1, requeued to go on from a checkpoint written in this task (none: it would start over forever)",
        f'if [ "$signal" = USR1 ] && [ "$({sweep} --state "$run_dir")" != complete ]; then',
        '  if [ "$(checkpoint)" != "$before" ]; then echo "requeued: the run goes on from its new checkpoint"',
        '    scontrol requeue "${SLURM_ARRAY_JOB_ID}_${i}"',
        '  else echo "not requeued: the run wrote no checkpoint in this task (give it more --time or a shorter '
        '--checkpoint-interval)"; fi',
        "fi",
        "exit $rc"]
    return "\n".join(lines) + "\n"


def main(argv=None):
    args = parse_args(argv)
    if args.state:
        print(run_state(args.state))
        return 0
    if args.move_aside:
        print(move_aside(args.move_aside))
        return 0
    if args.prepare:
        folder, command = args.prepare
        action, line = prepare(folder, shlex.split(command))
        if line:
            print(line, file=sys.stderr, flush=True)
        print(action)
        return 0
    runs = matrix(args, python="python")
    if args.run:
        runs = matrix(args, python=sys.executable)
        if run_local(runs, args.workers):
            sys.exit(1)
        return 0
    if args.slurm:
        with open(args.slurm, "w") as f:  # sweep.py's --prepare imports the script: the runs' python
            f.write(slurm_script(args, runs, interpreter(args, "python")))
        print(f"wrote {args.slurm}: {len(runs)} array tasks; submit with: sbatch {args.slurm}", file=sys.stderr)
        return 0
    states = [run_state(folder) for folder, _ in runs]
    for _, argv in runs:
        print(shlex.join(argv))
    print(f"{len(runs)} runs: {states.count('complete')} complete, {states.count('resumable')} resumable, "
          f"{states.count('interrupted')} interrupted, {states.count('running')} running, {states.count('absent')} "
          f"not started", file=sys.stderr)
    return 0


if __name__ == "__main__":
    main()
