"""A reproducible hostile-input pass over the env, the vector envs, load_policy, the
hyperparameter YAML, train.train and train.evaluate.

    python -m benchmarks.hostile_pass [--only AREA] [--jobs 2] [-o OUT.json]

Every attempt is (area, name, runner, arguments, expected name, want) and runs in a
spawned worker process (a fresh one after a timeout) under a memory cap, with a
--timeout (default 60 s). Outcomes:

  1 clear error:     ValueError/TypeError/KeyError/FileNotFoundError/RuntimeError (incl.
                     UntrustedFileError) or a CLI's SystemExit with a message, naming the
                     attempt's expected field/argument/file
  2 correct:         no exception, every output finite and the declared checks pass
  3 crash:           any other exception, or an allowed one whose message names nothing
  4 silent nonsense: non-finite outputs, a failed check, an invalid input accepted, or a
                     failing train start that left a run folder behind
  5 hang:            past the timeout, or an interrupt that did not stop a run
  6 code ran:        a crafted pickle / zip / YAML created its marker file (no trust given)

``want`` is "error" (the input is invalid: accepting it is outcome 4), "ok" (valid: an
error is still outcome 1 or 3 but is listed as refused-valid) or "either".
Ctrl-C writes what is done. The JSON holds every attempt.
"""

from __future__ import annotations

import argparse, base64, collections, io, json, os, pickle, re, shutil, signal, subprocess, sys, tempfile, time, zipfile
from fractions import Fraction
from pathlib import Path

NAN, INF = float("nan"), float("inf")
OUTCOMES = {1: "clear error", 2: "correct", 3: "crash/unhelpful", 4: "silent nonsense", 5: "hang/ignored interrupt",
            6: "crafted file ran code"}
AREAS = ("env", "vec", "load", "hyper", "train", "evaluate")
MEMORY_CAP = 4 << 30  # bytes of address space per worker: a huge allocation is a MemoryError, not the machine's
TINY = {"n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]}}
IDS = ("PlatoonGym/Thesis-v1", "PlatoonGym/Heterogeneous-v1", "PlatoonGym/HeterogeneousEgo-v1")
TH, HE, HEGO = IDS
NOACT = "@no_action"  # no first action given (None is one)
WORK: Path = Path(".")  # the pass's scratch folder (set in each worker)
_T: Path = Path(".")  # the current attempt's own folder


class Nonsense(Exception):
    """Outcome 4 with an exception to report (a failed start that left a run folder)."""


class CliCrash(Exception):
    """A command line that ended in a traceback (``kind``: its exception's name)."""

    def __init__(self, kind: str, msg: str) -> None:
        super().__init__(msg)
        self.kind = kind


# --- checks -----------------------------------------------------------------------------------


def _nonfinite(x, path="out"):
    import numpy as np
    if isinstance(x, dict):
        for k, v in x.items():
            if k == "gap" and isinstance(v, np.ndarray) and v.ndim >= 1:
                v = v[..., 1:]  # the leader's gap is +inf by definition
            bad = _nonfinite(v, f"{path}[{k!r}]")
            if bad:
                return bad
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            bad = _nonfinite(v, f"{path}[{i}]")
            if bad:
                return bad
    elif isinstance(x, (np.ndarray, np.generic, float, int)) and not isinstance(x, (bool, np.bool_)):
        a = np.asarray(x)
        if a.dtype.kind in "fc" and not np.isfinite(a).all():
            return f"{path}={a.ravel()[~np.isfinite(a.ravel())][:1]}"
    return None


def _names(field, msg: str) -> bool:
    if not field:
        return bool(msg.strip())
    for f in str(field).split("|"):
        flags = 0 if len(f) <= 2 else re.IGNORECASE
        if re.search(rf"(?<![A-Za-z0-9_]){re.escape(f)}(?![A-Za-z0-9_])", msg, flags) or (len(f) > 2 and f.lower() in msg.lower()):
            return True
    return False


def classify(exc, res, field, want):
    """(outcome, note) of one attempt (see the module docstring)."""
    if res.get("marker"):
        return 6, "the crafted file's code ran (marker created)"
    if res.get("hang"):
        return 5, res["hang"]
    if isinstance(exc, Nonsense):
        return 4, str(exc)
    if exc is not None:
        msg = str(exc)
        if isinstance(exc, SystemExit):
            ok = isinstance(exc.code, str) and bool(exc.code.strip())
        else:
            ok = isinstance(exc, (ValueError, TypeError, KeyError, FileNotFoundError, RuntimeError)) and not isinstance(exc, CliCrash)
        if ok and _names(field, msg):
            return 1, "refused a valid input" if want == "ok" else ""
        return 3, f"message does not name {field!r}" if ok else ""
    bad = _nonfinite(res.get("values", []))
    if bad:
        return 4, f"non-finite output {bad}"
    if res.get("problems"):
        return 4, "; ".join(res["problems"])
    if want == "error":
        return 4, "invalid input accepted: " + (res.get("note") or "ran without an error")
    return 2, res.get("note", "")


# --- crafted files ----------------------------------------------------------------------------


class _Touch:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):  # unpickling calls open(path, "w"): the marker appears
        return (open, (self.path, "w"))


def _marker() -> Path:
    return _T / "MARKER"


def _payload() -> bytes:
    return pickle.dumps(_Touch(str(_marker())), protocol=2)


def _crafted_zip(dst: Path) -> None:
    """The fixture's model.zip whose pickled ``data`` entry holds the payload."""
    with zipfile.ZipFile(WORK / "fixture" / "model.zip") as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "data":
                d = json.loads(data)
                for key in ("observation_space", "policy_class"):
                    d[key][":serialized:"] = base64.b64encode(_payload()).decode()
                data = json.dumps(d).encode()
            zout.writestr(item, data)


def _bomb(levels=9) -> str:
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"a{i}: &a{i} [{','.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def _content(value, where: Path):
    special = {"@payload": _payload, "@bomb": _bomb, "@deep": lambda: "[" * 200000 + "]" * 200000,
               "@huge": lambda: "x: " + "a" * (2 << 20) + "\n", "@garbage": lambda: os.urandom(4000),
               "@tag": lambda: f"!!python/object/apply:builtins.open [{str(_marker())!r}, 'w']\n",
               "@halfzip": lambda: (WORK / "fixture" / "model.zip").read_bytes()[:5000]}
    if value == "@crafted_zip":
        return _crafted_zip(where)
    if isinstance(value, str) and value.startswith("@json:"):  # the fixture's statistics, edited
        data = json.loads((WORK / "fixture" / "vecnormalize.json").read_text())
        for key, v in json.loads(value[6:]).items():
            data[key] = [NAN] + data[key][1:] if v == "@nan_list" else v
        value = json.dumps(data)
    value = special[value]() if isinstance(value, str) and value in special else value
    (where.write_bytes if isinstance(value, bytes) else where.write_text)(value)


def _folder(variant: dict) -> Path:
    """A policy / run folder: the fixture's run, an empty folder, or none, then edited."""
    import yaml
    base, folder = variant.get("base", "run"), _T / "policy"
    if base == "run":
        shutil.copytree(WORK / "fixture", folder)
    elif base == "empty":
        folder.mkdir()
    newest = sorted((folder / "checkpoints").iterdir())[-1].name if (folder / "checkpoints").is_dir() else ""
    for rel, value in variant.get("files", {}).items():
        path = folder / rel.replace("@newest", newest)
        if value is None:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        elif value == "@dir":
            path.unlink(missing_ok=True), path.mkdir()
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            _content(value, path)
    if variant.get("config"):
        config = yaml.safe_load((folder / "config.yaml").read_text())
        for dotted, value in variant["config"].items():
            *parents, key = dotted.split(".")
            node = config
            for p in parents:
                node = node[p]
            node.pop(key, None) if value == "@del" else node.__setitem__(key, value)
        (folder / "config.yaml").write_text(yaml.safe_dump(config))
    if variant.get("fix_manifest"):  # sizes as the edited files have them: the checkpoint stays complete
        manifest = folder / "checkpoints" / newest / "checkpoint.json"
        data = json.loads(manifest.read_text())
        data["files"] = {name: (manifest.parent / name).stat().st_size for name in data["files"]}
        manifest.write_text(json.dumps(data))
    return folder


# --- runners (executed in the workers) -------------------------------------------------------


def _drive(env, steps, policy=None, seed=0):
    import numpy as np
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    vals, problems = [obs, info], []
    for _ in range(steps):
        action = policy.predict(obs)[0] if policy is not None else rng.uniform(-1, 1, env.action_space.shape)
        obs, reward, term, trunc, info = env.step(action)
        vals += [action, obs, reward, info]
        if reward > 1e-9:
            problems.append(f"positive reward {reward} (every term is <= 0)")
        if term or trunc:
            obs, info = env.reset()
    if obs.shape != env.observation_space.shape:
        problems.append(f"observation shape {obs.shape} != space {env.observation_space.shape}")
    return {"values": vals, "problems": problems[:1]}


def r_env(env_id=TH, kwargs=None, steps=50, reset=None, action=NOACT, saturate=None):
    import gymnasium as gym, numpy as np, platoon_gym  # noqa: F401
    env = gym.make(env_id, **(kwargs or {}))
    if reset is None and isinstance(action, str) and action == NOACT:
        return _drive(env, steps)
    obs, info = env.reset(**(reset or {"seed": 0}))
    vals = [obs, info]
    if not (isinstance(action, str) and action == NOACT):
        obs, reward, term, trunc, info = env.step(action)
        vals += [obs, reward, info]
        u, lo, hi = info["u_applied"][1:], info["u_min"][1:], info["u_max"][1:]
        if saturate and not np.allclose(u, hi if saturate == "max" else lo):
            return {"values": vals, "problems": [f"huge action did not saturate: u_applied {u}"]}
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(np.zeros(env.action_space.shape))
        vals += [obs, reward, info]
        if term or trunc:
            break
    return {"values": vals}


def r_seq(seq):
    import gymnasium as gym, numpy as np, platoon_gym  # noqa: F401
    z = np.zeros(3)
    if seq == "step_before_reset":
        gym.make(TH).step(z)
    elif seq == "step_after_end":
        env = gym.make(TH, duration=0.3)
        env.reset(seed=0)
        while not any(env.step(z)[2:4]):
            pass
        env.step(z)
    elif seq.startswith("failed_reset"):
        env = gym.make(TH, **({"disable_env_checker": False} if seq.endswith("checker") else {}))
        try:
            env.reset(options={"scenario": "bogus"})
        except ValueError:
            pass
        return _drive(env, 50)
    elif seq == "failed_step_then_step":
        env = gym.make(TH)
        env.reset(seed=0)
        try:
            env.step([NAN] * 3)
        except ValueError:
            pass
        return {"values": [env.step(z)]}
    elif seq == "collision_then_reset":
        env = gym.make(TH, tau=0.1)
        env.reset(seed=0)
        vals, k = [], 0
        while True:
            out = env.step(np.array([1.0, -1.0, 1.0]))
            vals.append(out[:2])
            k += 1
            if out[2] or out[3] or k > 400:
                break
        note = "collided" if out[2] else "no collision within 400 steps"
        return {"values": vals + [_drive(env, 20)["values"]], "note": note}
    elif seq == "many_resets":
        env = gym.make(TH, duration=0.5)
        return _drive(env, 200)


def r_render(env_id=TH, kwargs=None, mode="rgb_array", steps=3, vec=0):
    import gymnasium as gym, numpy as np, platoon_gym  # noqa: F401
    if vec:
        env = gym.make_vec(env_id, num_envs=vec, vectorization_mode="vector_entry_point", render_mode=mode, **(kwargs or {}))
        env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape))
    else:
        env = gym.make(env_id, render_mode=mode, **(kwargs or {}))
        env.reset(seed=0)
        for _ in range(steps):
            env.step(np.zeros(env.action_space.shape))
    frame = env.render()
    if mode is None:
        return {"note": "render() without render_mode returned None" if frame is None else "returned a frame"}
    frames = list(frame) if isinstance(frame, (list, tuple)) or (isinstance(frame, np.ndarray) and frame.ndim == 4) else [frame]
    bad = [f for f in frames if not (isinstance(f, np.ndarray) and f.ndim == 3 and f.shape[2] == 3 and f.dtype == np.uint8)]
    return {"problems": [f"frame is not an RGB uint8 image: {type(bad[0]).__name__}"] if bad else []}


def r_vec(kind="gym", env_id=TH, n=2, kwargs=None, seed=0, options=None, actions=NOACT, steps=20, calls=()):
    import gymnasium as gym, numpy as np, platoon_gym  # noqa: F401
    if kind == "gym":
        env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **(kwargs or {}))
        if "step_first" in calls:
            env.step(np.zeros(env.action_space.shape))
        obs, info = env.reset(seed=seed, options=options)
        vals = [obs, info]
        for k in range(steps):
            a = actions if (k == 0 and not (isinstance(actions, str) and actions == NOACT)) else np.zeros(env.action_space.shape)
            vals += list(env.step(a))
        return {"values": vals, "problems": [] if obs.shape == env.observation_space.shape else ["obs shape"]}
    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv
    env = PlatoonSB3VecEnv(n, env_id=env_id, **(kwargs or {}))
    for call, arg in calls:
        getattr(env, call)(arg) if call != "step_first" else env.step(np.zeros((env.num_envs, *env.action_space.shape)))
    vals = [env.reset()]
    for k in range(steps):
        a = actions if (k == 0 and not (isinstance(actions, str) and actions == NOACT)) else np.zeros((env.num_envs, *env.action_space.shape))
        vals += list(env.step(a))
    return {"values": vals}


def _predict_check(policy):
    import gymnasium as gym, platoon_gym  # noqa: F401
    env = gym.make(TH)
    out = _drive(env, 20, policy)
    return out


def r_load(variant=None, spec=None, sub="", dt=0.1, max_s=None):
    from platoon_gym.train.policies import load_policy
    spec = spec if spec is not None else str((_T / "missing_policy") if variant.get("base") == "none" else _folder(variant) / sub)
    if variant is not None and "@newest" in spec:
        spec = spec.replace("@newest", sorted((Path(spec.split("@newest")[0])).iterdir())[-1].name)
    t0 = time.perf_counter()
    try:
        policy = load_policy(spec, dt=dt)
    except BaseException:
        if max_s is not None and time.perf_counter() - t0 > max_s:
            return {"hang": f"refused only after {time.perf_counter() - t0:.1f} s (> {max_s} s)"}
        raise
    return _predict_check(policy)


def _leftovers(log: Path) -> list[str]:
    return [str(p.relative_to(log)) for p in log.glob("*/*")] if log.is_dir() else []


def r_train(args=None, hp_file=None, resume=None, tiny=True, cli=None):
    from platoon_gym.train import train as T
    log = _T / "logs"
    if cli is not None:  # train.main in-process
        argv = [str(log) if a == "@logs" else a for a in cli]
        err = io.StringIO()
        try:
            import contextlib
            with contextlib.redirect_stderr(err):
                T.main(argv)
        except SystemExit as exc:
            if isinstance(exc.code, int) and exc.code:
                raise SystemExit((err.getvalue().strip().splitlines() or [""])[-1]) from None
            raise
        return {"values": []}
    kw = dict(algo="ppo", env_id=TH, n_timesteps=128, seed=0, log_folder=log, n_envs=1, eval_freq=0, eval_episodes=0)
    kw.update({k: (str(_T / "afile"), (_T / "afile").write_text("x"))[0] if v == "@file" else v for k, v in (args or {}).items()})
    hyper = dict(TINY) if tiny else {}
    if hp_file is not None:
        path = _T / "hp.yml"
        path.mkdir() if hp_file == "@dir" else _content(hp_file, path)
        kw["hyperparams_file"] = str(path)
        text = hp_file if isinstance(hp_file, str) else ""
        hyper = {k: v for k, v in hyper.items() if k not in text}
    hyper.update(kw.pop("hyperparams", {}))
    if resume is not None:
        kw = {"algo": "ppo", "env_id": HEGO, "n_timesteps": 64, "resume": str(_folder(resume)), "eval_freq": 0,
              "eval_episodes": 0, "log_folder": log, **(args or {})}
        hyper = None
    try:
        run_dir = T.train(hyperparams=hyper, **kw)
    except BaseException as exc:
        left = _leftovers(log)
        if left:
            raise Nonsense(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} -- "
                           f"and left a run folder behind: {left[0]}") from None
        raise
    import yaml
    status = yaml.safe_load((Path(run_dir) / "config.yaml").read_text()).get("status")
    out = _predict_check(__import__("platoon_gym.train.policies", fromlist=["x"]).load_policy(str(run_dir), dt=0.1))
    if not (Path(run_dir) / "model.zip").is_file() or str(status).startswith(("running", "interrupted")):
        out["problems"] = out["problems"] + [f"run status {status!r}, model.zip present: {(Path(run_dir) / 'model.zip').is_file()}"]
    return out


def _cli_exit(proc_rc: int, stderr: str):
    if proc_rc == 0:
        return
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    if "Traceback (most recent call last)" in stderr:
        last = lines[-1] if lines else ""
        raise CliCrash(last.split(":")[0].strip() or "Traceback", last)
    raise SystemExit(lines[-1] if lines else f"exit status {proc_rc}, no message")


def r_cli(args, base=True, sigint=None, sentinel=False):
    out = _T / "out"
    table = {"@out": lambda: str(out), "@file": lambda: (_T / "afile").write_text("x") or str(_T / "afile"),
             "@run": lambda: str(_folder({})), "@crafted": lambda: str(_folder({"base": "empty",
                                                                                 "files": {"model.zip": "@crafted_zip"}}))}
    argv = [table[a]() if a in table else a for a in args]
    if base:
        argv += [a for a in ("--suite", "quick", "--no-gif", "--no-progress") if a not in argv] + \
                (["-o", str(out)] if "-o" not in argv else [])
    if sentinel:
        out.mkdir(), (out / "keep.txt").write_text("user data")
    cmd = [sys.executable, "-m", "platoon_gym.train.evaluate", *argv]
    log = open(_T / "stderr.txt", "w+")
    pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint == "ignored" else None
    proc = subprocess.Popen(cmd, cwd=_T, stdout=subprocess.DEVNULL, stderr=log, preexec_fn=pre)
    try:
        if sigint:
            t0 = time.time()
            while time.time() - t0 < 30 and proc.poll() is None and not (out / "results.jsonl").is_file():
                time.sleep(0.2)
            time.sleep(1.0)
            if proc.poll() is not None:
                return {"note": "the run ended before the SIGINT could be sent"}
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                return {"hang": "still running 15 s after SIGINT (SIGINT ignored as a background job inherits it)"}
            partial = (out / "report.md").is_file() and "artial" in (out / "report.md").read_text()
            return {"problems": [] if proc.returncode == 130 and partial else
                    [f"after SIGINT: exit {proc.returncode}, partial report: {partial}"], "note": "stopped by SIGINT"}
        proc.wait(45)
    except subprocess.TimeoutExpired:
        return {"hang": "evaluate ran past 45 s"}
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log.seek(0)
    _cli_exit(proc.returncode, log.read())
    problems = [] if (out / "report.md").is_file() or "-o" in args else ["no report.md written"]
    if sentinel:
        helped = subprocess.run(cmd[:3] + ["--help"], capture_output=True, text=True).stdout
        if "--overwrite" in helped:
            problems.append("non-empty output folder accepted without --overwrite")
        note = ("keep.txt kept" if (out / "keep.txt").is_file() else "keep.txt gone") + \
               ("" if "--overwrite" in helped else "; the CLI has no --overwrite flag: ran into the non-empty folder")
        return {"problems": problems, "note": note}
    return {"problems": problems}


def r_fixture():
    """The trained run the load / resume / evaluate attempts start from."""
    from platoon_gym.train.train import train
    run = train("ppo", HEGO, 128, 0, log_folder=WORK / "fixture_logs", n_envs=2, eval_freq=0, eval_episodes=0,
                hyperparams={**TINY, "normalize": {"norm_obs": True, "norm_reward": False}})
    shutil.copytree(run, WORK / "fixture")
    pickle.loads(_payload())  # the payload works: the marker appears when it is unpickled
    assert _marker().is_file(), "payload did not create its marker"
    return {}


RUNNERS = {f.__name__: f for f in (r_env, r_seq, r_render, r_vec, r_load, r_train, r_cli, r_fixture)}


def run_one(fn, kw, field, want):
    global _T
    _T = Path(tempfile.mkdtemp(dir=WORK, prefix="a"))
    t0, exc, res = time.perf_counter(), None, {}
    os.chdir(_T)  # relative paths an attempt writes (a default log folder, a spec's own 'touch') stay in its folder
    try:
        res = RUNNERS[fn](**kw) or {}
    except BaseException as e:  # noqa: BLE001 - every outcome is data here
        exc = e
    os.chdir(WORK)
    res["marker"] = _marker().is_file() and fn != "r_fixture"
    outcome, note = classify(exc, res, field, want)
    etype = getattr(exc, "kind", type(exc).__name__) if exc is not None else ""
    msg = (str(exc).strip().splitlines() or [""])[0][:300] if exc is not None else ""
    shutil.rmtree(_T, ignore_errors=True)
    return outcome, etype, msg, note, round(time.perf_counter() - t0, 3)


def _worker(conn, work):
    import resource, warnings
    global WORK
    WORK = Path(work)
    os.setpgid(0, 0)  # its own group: a timeout kills it with everything it started
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))
    os.environ["MPLBACKEND"] = "Agg"
    os.chdir(WORK)
    fd = os.open(WORK / f"worker_{os.getpid()}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 1), os.dup2(fd, 2)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    warnings.simplefilter("ignore")
    while (msg := conn.recv()) is not None:
        conn.send(run_one(*msg))


# --- the attempts ------------------------------------------------------------------------------


def _valid(value, bounds, n=None) -> bool:
    import numpy as np
    items = list(value) if isinstance(value, (list, np.ndarray)) and n else [value]
    if n and isinstance(value, (list, np.ndarray)) and (np.ndim(value) != 1 or len(items) != n):
        return False
    for v in items:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating, Fraction)):
            return False
        try:
            if not bounds.contains(float(v)):
                return False
        except OverflowError:
            return False
    return True


def _numeric_values(bounds, mid, per_truck=0):
    """(label, value) pairs: the range's edges just outside, non-finite, extreme, wrong types."""
    import numpy as np
    lo, hi = bounds.low, bounds.high
    out = [("below", lo - 1e-3 * max(1.0, abs(lo))), ("above", hi + 1e-3 * max(1.0, abs(hi))), ("nan", NAN),
           ("inf", INF), ("-inf", -INF), ("1e308", 1e308), ("-1e308", -1e308), ("1e-308", 1e-308),
           ("str", str(mid)), ("None", None), ("bool", True), ("dict", {"a": mid}), ("huge_int", 10**400),
           ("complex", complex(mid, 1)), ("np_float32", np.float32(mid)), ("fraction", Fraction(mid).limit_denominator(1000))]
    if per_truck:
        m = [mid] * per_truck
        out += [("list_short", m[:2]), ("list_long", m + [mid]), ("nested", [m]), ("list_nan", m[:2] + [NAN] + m[3:]),
                ("list_str", m[:2] + ["a"] + m[3:]), ("list_bool", [True] + m[1:]), ("list_None", [None] + m[1:]),
                ("ndarray", np.array(m)), ("ndarray_2d", np.full((2, 2), mid)), ("list_valid", m)]
    else:
        out += [("list", [mid])]
    return out


def env_attempts():
    import inspect
    import numpy as np
    import platoon_gym
    from platoon_gym import config as C, params as P, schema as S
    from platoon_gym.baselines import BASELINE_NAMES
    from platoon_gym.scenarios import PARAMETER_BOUNDS, SCENARIOS
    A, covered = [], set()

    def add(arg, label, kwargs, want, field=None, env_id=TH, **more):
        covered.add(arg)
        A.append(("env", f"{env_id.split('/')[1]}:{arg}={label}", "r_env", {"env_id": env_id, "kwargs": kwargs, **more},
                  field or arg, want))

    mids = {"tau": 1.0, "h": 0.5, "r": 2.5, "L": 16.5, "u_min": -5.0, "u_max": 5.0, "v2v_delay": 0.2, "v2v_loss": 0.1,
            "v2v_burst_length": 2.0}
    for p in S.TRUCK_PARAMETERS:
        for label, v in _numeric_values(p.bounds, mids[p.name], per_truck=4):
            add(p.name, label, {p.name: v}, "ok" if v is None or _valid(v, p.bounds, 4) else "error")
        for env_id in IDS[1:]:  # the randomising ids: a value against their own settings
            for label, v in (("nan", NAN), ("above", p.bounds.high * 2 + 1), ("mid", mids[p.name])):
                kw = {p.name: v, **({"randomize": {}} if p.name == "tau" else {})}
                add(p.name, label, kw, "ok" if _valid(v, p.bounds) else "error", env_id=env_id)
    scalars = {"v_ref": (P.V_REF_BOUNDS, 20.0), "dt": (C.DT_BOUNDS, 0.1), "duration": (C.DURATION_BOUNDS, 30.0),
               "initial_spacing_error_std": (C.SPACING_STD_BOUNDS, 0.5)}
    for arg, (bounds, mid) in scalars.items():
        for label, v in _numeric_values(bounds, mid):
            short = arg == "duration" and _valid(v, bounds) and float(v) < 0.1  # shorter than dt
            add(arg, label, {arg: v}, "ok" if _valid(v, bounds) and not short else "error")
    add("duration", "below_dt", {"duration": 0.05}, "error")
    add("dt", "min_valid", {"dt": 1e-3}, "ok")
    add("dt", "max_valid", {"dt": 2.0}, "ok")
    for label, v, want in (("1", 1, "error"), ("0", 0, "error"), ("-1", -1, "error"), ("1001", 1001, "error"),
                           ("2", 2, "ok"), ("1000", 1000, "ok"), ("float", 4.0, "error"), ("str", "4", "error"),
                           ("bool", True, "error"), ("None", None, "error"), ("nan", NAN, "error"),
                           ("huge", 10**30, "error"), ("-huge", -10**30, "error"), ("np_int", np.int64(6), "ok")):
        add("n_trucks", label, {"n_trucks": v}, want, steps=10)
    choices = {"order": P.ORDERS, "order_scope": P.ORDER_SCOPES, "leader_saturation": P.LEADER_SATURATION_MODES,
               "control": C.CONTROL_MODES, "v2v_loss_model": S.LOSS_MODELS, "scenario": tuple(SCENARIOS),
               "follower_baseline": BASELINE_NAMES}
    for arg, options in choices.items():
        env_id = HEGO if arg == "follower_baseline" else TH
        for label, v in (("bogus", "bogus"), ("empty", ""), ("None", None), ("int", 1), ("list", [options[0]]),
                         ("upper", options[-1].upper()), ("bytes", options[0].encode())):
            add(arg, label, {arg: v}, "error", env_id=env_id)
        for v in options:
            add(arg, v, {arg: v}, "ok", env_id=env_id, steps=30)
    for label, v, want in (("1", 1, "error"), ("0", 0, "error"), ("5", 5, "error"), ("-1", -1, "error"),
                           ("str", "2", "error"), ("float", 2.0, "error"), ("bool", True, "error"),
                           ("None", None, "error"), ("huge", 10**30, "error"), ("random", "random", "ok"),
                           ("2", 2, "ok"), ("4", 4, "ok"), ("np_int", np.int64(3), "ok")):
        add("ego", label, {"ego": v}, want, env_id=HEGO)
    for label, v, want in (("str", "abc", "error"), ("None", None, "error"), ("two", [-1, -1], "error"),
                           ("four", [-1] * 4, "error"), ("zero", [0, 0, 0], "error"), ("unstable", [1, -1, -1], "error"),
                           ("nan", [NAN] * 3, "error"), ("inf", [-INF] * 3, "error"), ("fast", [-51] * 3, "error"),
                           ("slow", [-1e-4] * 3, "error"), ("tiny", [-1e-308] * 3, "error"),
                           ("not_conjugate", [complex(-1, 1), -1, -1], "error"), ("dict", {"a": 1}, "error"),
                           ("strings", ["a", "b", "c"], "error"), ("bools", [True] * 3, "error"),
                           ("huge_int", [10**400] * 3, "error"), ("nested", [[-1, -1, -1]], "either"),
                           ("conjugate", [complex(-1, 1), complex(-1, -1), -2], "ok"), ("fastest", [-50] * 3, "ok"),
                           ("slowest", [-1e-3] * 3, "ok")):
        add("leader_poles", label, {"leader_poles": v}, want)
    for label, v, want, field in (
            ("unknown", {"bogus": 1}, "error", "bogus"), ("negative", {"spacing_error": -1}, "error", "spacing_error"),
            ("nan", {"jerk": NAN}, "error", "jerk"), ("inf", {"jerk": INF}, "error", "jerk"),
            ("above", {"collision": 1e7}, "error", "collision"), ("str_weight", {"collision": "1"}, "error", "collision"),
            ("bool", {"collision": True}, "error", "collision"), ("huge_int", {"spacing_error": 10**400}, "error", "spacing_error"),
            ("not_mapping", "x", "error", None), ("list", [1, 2], "error", None), ("None", None, "ok", None),
            ("max", {k: 1e6 for k in ("spacing_error", "relative_speed", "control_effort", "jerk", "energy", "collision")}, "ok", None),
            ("zeros", {"spacing_error": 0, "collision": 0}, "ok", None)):
        add("reward_weights", label, {"reward_weights": v}, want, field)
    for label, v, want, field in (
            ("unknown", {"bogus": 1}, "error", "bogus"), ("negative", {"gap": -1}, "error", "gap"),
            ("nan", {"gap": NAN}, "error", "gap"), ("inf", {"speed": INF}, "error", "speed"),
            ("above", {"gap": 1e4}, "error", "gap"), ("str", {"gap": "1"}, "error", "gap"),
            ("bool", {"acceleration": True}, "error", "acceleration"), ("not_mapping", "x", "error", None),
            ("list", [1.0], "error", None), ("max", {"speed": 1000.0, "gap": 1000.0}, "ok", None),
            ("tiny", {"acceleration": 1e-308}, "ok", None), ("all", dict.fromkeys(S.NOISY_MEASUREMENTS, 0.5), "ok", None)):
        add("sensor_noise", label, {"sensor_noise": v}, want, field)
    comm = (("ge_loss_above_burst_bound", {"v2v_loss_model": "gilbert_elliott", "v2v_loss": 0.9, "v2v_burst_length": 1.0},
             "error", "v2v_loss|burst"), ("ge_valid", {"v2v_loss_model": "gilbert_elliott", "v2v_loss": 0.5,
                                                        "v2v_burst_length": 5.0}, "ok", None),
            ("ge_max_burst", {"v2v_loss_model": "gilbert_elliott", "v2v_loss": 0.999, "v2v_burst_length": 1e6}, "ok", None),
            ("ge_randomized_loss", {"v2v_loss_model": "gilbert_elliott", "randomize": {"v2v_loss": (0.0, 1.0)}},
             "error", "v2v_loss|burst"), ("all_lost", {"v2v_loss": 1.0}, "ok", None),
            ("max_delay", {"v2v_delay": 10.0}, "ok", None), ("max_delay_fine_dt", {"v2v_delay": 10.0, "dt": 1e-3}, "ok", None),
            ("delay_list", {"v2v_delay": [0, 0.1, 0.2, 10.0]}, "ok", None))
    for label, kw, want, field in comm:
        add("v2v_loss_model", label, kw, want, field or "v2v_loss_model")
    for label, v, want, field in (
            ("not_mapping", "x", "error", "randomize"), ("list", [("tau", (0.4, 1))], "error", "randomize"),
            ("unknown", {"bogus": (0, 1)}, "error", "bogus"), ("reversed", {"h": (1.2, 0.4)}, "error", "h"),
            ("outside_low", {"h": (0.01, 1)}, "error", "h"), ("outside_high", {"r": (0.4, 200)}, "error", "r"),
            ("nan", {"h": (NAN, 1)}, "error", "h"), ("inf", {"L": (1, INF)}, "error", "L"),
            ("strings", {"h": ("a", "b")}, "error", "h"), ("scalar", {"h": 1.0}, "error", "h"),
            ("triple", {"h": (0.4, 0.5, 0.6)}, "error", "h"), ("str", {"h": "ab"}, "error", "h"),
            ("dict", {"h": {"low": 0.4, "high": 1}}, "error", "h"), ("given_and_drawn", {"tau": (0.4, 1.2)}, "error", "tau"),
            ("u_min_positive", {"u_min": (-2, 1)}, "error", "u_min"), ("point", {"h": (0.5, 0.5)}, "ok", None),
            ("extremes", {"h": (0.05, 10.0), "v2v_delay": (0.0, 10.0)}, "ok", None),
            ("u_limits", {"u_min": (-5, -2), "u_max": (1, 5)}, "ok", None), ("empty", {}, "ok", None)):
        add("randomize", label, {"randomize": v, **({"tau": 1.0} if label == "given_and_drawn" else {})}, want, field)
    for name, params in PARAMETER_BOUNDS.items():
        for param, allowed in params.items():
            if isinstance(allowed, int):
                values = [("0", 0, "error"), ("above", allowed + 1, "error"), ("float", 2.5, "error"),
                          ("str", "2", "error"), ("bool", True, "error"), ("None", None, "error"),
                          ("huge", 10**30, "error"), ("max", allowed, "ok")]
            else:
                bounds, _unit = allowed
                values = [(lb, v, "ok" if _valid(v, bounds) else "error") for lb, v in _numeric_values(bounds, 1.0)
                          if lb in ("below", "above", "nan", "inf", "1e308", "str", "None", "bool")]
            for label, v, want in values:
                add("scenario_params", f"{name}.{param}={label}", {"scenario": name, "scenario_params": {param: v}},
                    want, param, steps=30)
            first = next(iter(params))
            if param == first:
                add("reset_options", f"{name}.{param}=nan",
                    {}, "error", param, reset={"seed": 0, "options": {"scenario": name, "scenario_params": {param: NAN}}})
    for label, kw, want, field in (
            ("random_low_above_high", {"scenario": "random", "scenario_params": {"low_frequency": 1.0, "high_frequency": 0.1}},
             "error", "low_frequency"), ("thesis_with_param", {"scenario": "thesis", "scenario_params": {"depth": 1}},
                                         "error", "depth"),
            ("unknown_param", {"scenario": "brake", "scenario_params": {"bogus": 1}}, "error", "bogus"),
            ("params_str", {"scenario_params": "x"}, "error", "scenario_params"),
            ("params_list", {"scenario_params": [1]}, "error", "scenario_params"),
            ("brake_edges", {"scenario": "brake", "scenario_params": {"depth": 50.0, "start": 0.0, "duration": 1e7}}, "ok", None),
            ("sine_nyquist", {"scenario": "sinusoid", "scenario_params": {"frequency": 100.0, "amplitude": 50.0}}, "ok", None),
            ("stop_and_go_max", {"scenario": "stop_and_go", "scenario_params": {"cycles": 500, "period": 1e-3}}, "ok", None)):
        add("scenario_params", label, kw, want, field)
    for label, reset, want, field in (
            ("options_str", {"options": "x"}, "error", "options"), ("options_list", {"options": [1]}, "error", "options"),
            ("unknown_key", {"options": {"bogus": 1}}, "error", "bogus"),
            ("bad_scenario", {"options": {"scenario": "bogus"}}, "error", "bogus|scenario"),
            ("scenario_int", {"options": {"scenario": 1}}, "error", "scenario"),
            ("params_str", {"options": {"scenario_params": "x"}}, "error", "scenario_params"),
            ("thesis_params", {"options": {"scenario_params": {"depth": 2}}}, "error", "depth"),
            ("valid", {"options": {"scenario": "random", "scenario_params": {"std": 0.5}}}, "ok", None),
            ("seed=-1", {"seed": -1}, "error", "seed"), ("seed=1.5", {"seed": 1.5}, "error", "seed"),
            ("seed=str", {"seed": "0"}, "error", "seed"), ("seed=list", {"seed": [0]}, "error", "seed"),
            ("seed=2**64", {"seed": 2**64}, "either", "seed"), ("seed=2**200", {"seed": 2**200}, "either", "seed"),
            ("seed=bool", {"seed": True}, "error", "seed"), ("seed=nan", {"seed": NAN}, "error", "seed"),
            ("seed=np_int", {"seed": np.int64(5)}, "ok", None), ("seed=None", {"seed": None}, "ok", None)):
        add("reset", label, {}, want, field, reset=reset)
    for label, action, want, sat in (
            ("short", [0.0] * 2, "error", None), ("long", [0.0] * 4, "error", None), ("column", np.zeros((3, 1)), "either", None),
            ("row", np.zeros((1, 3)), "either", None), ("scalar", 0.5, "error", None), ("nan", [NAN] * 3, "error", None),
            ("inf", [INF] * 3, "error", None), ("-inf", [-INF] * 3, "error", None), ("1e308", [1e308] * 3, "ok", "max"),
            ("-1e308", [-1e308] * 3, "ok", "min"), ("1e30", [1e30] * 3, "ok", "max"), ("strings", ["a"] * 3, "error", None),
            ("str", "abc", "error", None), ("None", None, "error", None), ("complex", [1j] * 3, "error", None),
            ("complex_array", np.zeros(3, complex), "error", None), ("ragged", [[1, 2], [3]], "error", None),
            ("dict", {"a": 1}, "error", None), ("float32", np.zeros(3, np.float32), "ok", None),
            ("int", np.zeros(3, int), "ok", None), ("bools", [True, False, True], "either", None),
            ("huge_int", [10**400] * 3, "error", None), ("object", np.array([1.0, "x", 2.0], dtype=object), "error", None)):
        add("step", label, {}, want, "action", action=action, saturate=sat, steps=20)
    add("unknown_kwarg", "foo", {"foo": 1}, "error", "foo")
    for label, mode, want, field, kw in (("rgb_array", "rgb_array", "ok", None, {}), ("human", "human", "either", "human|display", {}),
                                         ("None", None, "ok", None, {}), ("bogus", "bogus", "error", "render_mode", {}),
                                         ("ansi", "ansi", "error", "render_mode", {}), ("int", 1, "error", "render_mode", {}),
                                         *((f"n_trucks={n}", "rgb_array", "ok", None, {"n_trucks": n}) for n in (2, 10, 100, 1000))):
        covered.add("render_mode")
        A.append(("env", f"render:{label}", "r_render", {"mode": mode, "kwargs": kw}, field or "render_mode", want))
    A.append(("env", "render:vector_rgb_array", "r_render", {"mode": "rgb_array", "vec": 2}, "render_mode", "ok"))
    A.append(("env", "render:vector_human", "r_render", {"mode": "human", "vec": 2}, "render_mode", "error"))
    for seq, field, want in (("step_before_reset", "reset", "error"), ("step_after_end", "reset", "error"),
                             ("failed_reset_then_reset_and_step", None, "ok"),
                             ("failed_reset_then_reset_and_step_with_checker", None, "ok"),
                             ("failed_step_then_step", None, "ok"), ("collision_then_reset", None, "ok"),
                             ("many_resets", None, "ok")):
        A.append(("env", f"sequence:{seq}", "r_seq", {"seq": seq}, field, want))
    missing = set(inspect.signature(platoon_gym.PlatoonEnv.__init__).parameters) - covered - {"self"}
    if missing:
        print(f"note: constructor arguments without attempts: {sorted(missing)}")
    return A


def vec_attempts():
    import numpy as np
    A = []

    def add(name, field, want, **kw):
        A.append(("vec", name, "r_vec", kw, field, want))

    for kind in ("gym", "sb3"):
        arg = "num_envs" if kind == "gym" else "n_platoons|num_envs"
        for label, n, want in (("0", 0, "error"), ("-1", -1, "error"), ("huge", 10**12, "error"), ("str", "2", "error"),
                               ("float", 2.5, "error"), ("bool", True, "error"), ("None", None, "error"),
                               ("big_valid", 20000, "ok")):
            add(f"{kind}:n={label}", arg, want, kind=kind, n=n, steps=3)
        for label, pek, want, field in (
                ("str", "x", "error", "per_env_kwargs"), ("dict", {"tau": 1}, "error", "per_env_kwargs"),
                ("short", [{}], "error", "per_env_kwargs"), ("ints", [1, 2], "error", "per_env_kwargs"),
                ("nan_entry", [{"tau": NAN}, {}], "error", "tau"), ("render_entry", [{"render_mode": "rgb_array"}, {}], "error", "render_mode"),
                ("n_trucks_differ", [{"n_trucks": 5}, {}], "error", "n_trucks"), ("dt_differ", [{"dt": 0.2}, {}], "error", "dt"),
                ("unknown", [{"bogus": 1}, {}], "error", "bogus"), ("scenario", [{"scenario": "bogus"}, {}], "error", "bogus|scenario"),
                ("None_entries", [None, None], "ok", None), ("sweep", [{"tau": 0.5}, {"tau": 2.0}], "ok", None)):
            add(f"{kind}:per_env_kwargs={label}", field, want, kind=kind, kwargs={"per_env_kwargs": pek})
        shape = (2, 3)
        for label, a, want in (("wrong_shape", np.zeros(3), "error"), ("nan", np.full(shape, NAN), "error"),
                               ("inf", np.full(shape, INF), "error"), ("strings", [["a"] * 3] * 2, "error"),
                               ("complex", np.zeros(shape, complex), "error"), ("None", None, "error"),
                               ("1e308", np.full(shape, 1e308), "ok"), ("ragged", [[0, 0], [0]], "error"),
                               ("too_many", np.zeros((3, 3)), "error")):
            add(f"{kind}:actions={label}", "action", want, kind=kind, actions=a, steps=5)
        add(f"{kind}:step_before_reset", "reset", "error", kind=kind,
            calls=("step_first",) if kind == "gym" else (("step_first", None),))
    for label, seed, want in (("-1", -1, "error"), ("float", 1.5, "error"), ("str", "0", "error"), ("short_list", [0], "error"),
                              ("list_str", [0, "a"], "error"), ("2**64", 2**64, "either"), ("bool", True, "error"),
                              ("list_None", [None, 3], "ok"), ("np_int", np.int64(4), "ok"), ("None", None, "ok")):
        add(f"gym:seed={label}", "seed", want, seed=seed)
    for label, opts, want, field in (
            ("str", "x", "error", "options"), ("short_list", [{}], "error", "options"),
            ("bad_scenario", [{"scenario": "bogus"}, None], "error", "bogus|scenario"),
            ("mask_list", {"reset_mask": [True, False]}, "error", "reset_mask"),
            ("mask_none_true", {"reset_mask": np.array([False, False])}, "error", "reset_mask"),
            ("ints", [1, 2], "error", "options"), ("per_env", [{"scenario": "brake"}, {"scenario": "random"}], "ok", None)):
        add(f"gym:options={label}", field, want, options=opts)
    for label, mes, want in (("0", 0, "error"), ("-1", -1, "error"), ("float", 1.5, "error"), ("str", "5", "error"),
                             ("1", 1, "ok")):
        add(f"gym:max_episode_steps={label}", "max_episode_steps", want, kwargs={"max_episode_steps": mes})
    for label, kw, want, field in (("agents", {"kwargs": {"agents": "bogus"}}, "error", "agents"),
                                   ("infos", {"kwargs": {"infos": "bogus"}}, "error", "infos"),
                                   ("env_id", {"env_id": "PlatoonGym/Bogus-v0"}, "error", "Bogus"),
                                   ("reset_options", {"kwargs": {"reset_options": "x"}}, "error", "reset_options"),
                                   ("follower_on_ego", {"env_id": HEGO, "kwargs": {"agents": "follower"}}, "error", "agents|control"),
                                   ("follower", {"kwargs": {"agents": "follower"}}, "ok", None),
                                   ("kwargs_nan", {"kwargs": {"v_ref": NAN}}, "error", "v_ref")):
        kw = {"kind": "sb3", **kw}
        add(f"sb3:{label}", field, want, **kw)
    for label, calls, want in ((("seed_str"), (("seed", "x"),), "error"), ("seed_-1", (("seed", -1),), "error"),
                               ("seed_float", (("seed", 1.5),), "error"), ("set_options_str", (("set_options", "x"),), "error"),
                               ("set_options_bad_scenario", (("set_options", {"scenario": "bogus"}),), "error")):
        add(f"sb3:{label}", "seed" if "seed" in label else "options|scenario|bogus", want, kind="sb3", calls=calls)
    return A


def load_attempts():
    A = []

    def add(name, field, want, **kw):
        A.append(("load", name, "r_load", kw, field, want))

    run = lambda **v: {"base": "run", **v}  # noqa: E731
    add("nonexistent_path", "missing_policy", "error", variant={"base": "none"})
    add("empty_folder", "model.zip", "error", variant={"base": "empty"})
    for label, content in (("empty", b""), ("garbage", "@garbage"), ("crafted", "@crafted_zip")):
        add(f"bare_{label}_model_zip", "trust|model.zip", "error", variant={"base": "empty", "files": {"model.zip": content}})
    add("bare_crafted_zip_file_path", "trust|model.zip", "error", variant={"base": "empty", "files": {"model.zip": "@crafted_zip"}},
        sub="model.zip")
    for label, content in (("empty", b""), ("garbage", "@garbage"), ("truncated", "@halfzip"), ("directory", "@dir")):
        add(f"run_model_zip_{label}", "model.zip", "either" if label == "directory" else "error",
            variant=run(files={"model.zip": content}))
    add("run_model_zip_crafted_data", None, "ok", variant=run(files={"model.zip": "@crafted_zip"}))
    add("run_model_zip_crafted_data_file_path", None, "ok", variant=run(files={"model.zip": "@crafted_zip"}), sub="model.zip")
    for key in ("algo", "setup", "hyperparams", "policy_io", "n_controlled"):
        add(f"config_missing_{key}", key, "error", variant=run(config={key: "@del"}))
    for label, config, field, want in (
            ("algo_dqn", {"algo": "dqn"}, "algo", "error"), ("algo_sac", {"algo": "sac"}, "model.zip|sac|weights", "error"),
            ("algo_int", {"algo": 1}, "algo", "error"), ("setup_bogus", {"setup": "bogus"}, "setup", "error"),
            ("hyperparams_str", {"hyperparams": "x"}, "hyperparams", "error"),
            ("n_controlled_0", {"n_controlled": 0}, "n_controlled", "error"),
            ("n_controlled_str", {"n_controlled": "1"}, "n_controlled", "error"),
            ("n_controlled_bool", {"n_controlled": True}, "n_controlled", "error"),
            ("policy_io_str", {"policy_io": "x"}, "policy_io", "error"),
            ("policy_io_unknown", {"policy_io.bogus": 1}, "bogus", "error"),
            ("policy_io_obs_scaling", {"policy_io.obs_scaling": "bogus"}, "obs_scaling", "error"),
            ("policy_io_action_scale", {"policy_io.action_scale": -1}, "action_scale", "error"),
            ("policy_io_columns_unknown", {"policy_io.columns": ["bogus"]}, "columns", "error"),
            ("policy_io_columns_str", {"policy_io.columns": "gap"}, "columns", "error"),
            ("policy_io_obs_scale_zero", {"policy_io.obs_scale": [0.0] * 12}, "obs_scale", "error"),
            ("policy_io_obs_scale_short", {"policy_io.obs_scale": [1.0]}, "obs_scale", "error"),
            ("policy_io_deadzone", {"policy_io.deadzone": 1.5}, "deadzone", "error"),
            ("net_arch_mismatch", {"hyperparams.policy_kwargs.net_arch": [16]}, "model.zip|net_arch", "error"),
            ("net_arch_str", {"hyperparams.policy_kwargs.net_arch": "big"}, "net_arch", "error"),
            ("activation_unknown", {"hyperparams.policy_kwargs.activation_fn": "swish"}, "activation_fn", "error"),
            ("policy_cnn", {"hyperparams.policy": "CnnPolicy"}, "policy", "error"),
            ("normalize_str", {"normalize": "yes"}, "normalize", "error"),
            ("dt_str", {"dt": "abc"}, "dt", "error"), ("dt_nan", {"dt": NAN}, "dt", "either"),
            ("status_running", {"status": "running"}, None, "ok")):
        add(f"config_{label}", field, want, variant=run(config=config))
    for label, content, want in (("corrupt", "{", "error"), ("empty", "", "error"), ("list", "[1, 2]", "error"),
                                 ("wrong_format", '{"format": "other"}', "error"), ("missing", None, "error")):
        add(f"vecnormalize_json_{label}", "vecnormalize.json", want, variant=run(files={"vecnormalize.json": content}))
    for label, change in (("obs_var_negative", {"obs_var": -1.0}), ("clip_obs_negative", {"clip_obs": -1}),
                          ("mean_nan", {"obs_mean": "@nan_list"}), ("stats_short_both", {"obs_mean": [0.0], "obs_var": [1.0]}), ("mean_short", {"obs_mean": [0.0]}),
                          ("norm_obs_str", {"norm_obs": "yes"}), ("epsilon_zero", {"epsilon": 0})):
        field = next(iter(change))
        add(f"vecnormalize_json_{label}", field if "short" not in label else "obs_mean|obs_var|shape", "error",
            variant=run(files={"vecnormalize.json": f"@json:{json.dumps(change)}"}))
    add("vecnormalize_pkl_crafted", "trust|vecnormalize.pkl", "error",
        variant=run(files={"vecnormalize.json": None, "vecnormalize.pkl": "@payload"}))
    for label, content in (("alias_bomb", "@bomb"), ("deep_nesting", "@deep"), ("malformed", "algo: [ppo\n"),
                           ("list", "- 1\n- 2\n"), ("python_tag", "@tag"), ("huge", "@huge"), ("empty", ""),
                           ("invalid_utf8", b"\xff\xfe algo: ppo"), ("scalar", "42\n")):
        add(f"config_yaml_{label}", "config.yaml", "error", variant=run(files={"config.yaml": content}), max_s=5)
    add("checkpoint_folder", None, "ok", variant=run(), sub="checkpoints/@newest")
    add("checkpoint_manifest_corrupt_running", "checkpoint|model.zip", "either",
        variant=run(files={"checkpoints/@newest/checkpoint.json": "{", "model.zip": None}, config={"status": "running"}))
    add("spec_without_zip_suffix", None, "ok", variant=run(), sub="model")
    for spec, field, want in (
            ("static_feedback:margin=-1", "margin", "error"), ("static_feedback:margin=nan", "margin", "error"),
            ("static_feedback:margin=1e308", "margin", "either"), ("cacc:dt=abc", "dt", "error"), ("cacc:dt=0", "dt", "error"),
            ("mpc:horizon=0", "horizon", "error"), ("mpc:horizon=-1", "horizon", "error"), ("mpc:horizon=1.5", "horizon", "error"),
            ("mpc:horizon=10**9", "horizon", "error"), ("mpc:horizon=100000", "horizon", "either"),
            ("acc:foo=1", "foo", "error"), ("cacc:layout=bogus", "layout", "error"),
            ("cacc_v2v:layout='centralised'", "layout", "error"), ("static_feedback:gains=(nan,1)", "gains", "error"),
            ("static_feedback:gains='ab'", "gains", "error"), ("cacc:poles=(1,1,1)", "poles", "error"),
            ("cacc:max_message_age=-1", "max_message_age", "error"), ("cacc_fallback:fallback_headway=-1", "fallback_headway", "error"),
            ("static_feedback:", "static_feedback", "error"), ("static_feedback:margin", "static_feedback|margin", "error"),
            ("static_feedback:=1", "static_feedback", "error"),
            ("static_feedback:margin=__import__('os').system('touch MARKER')", "margin", "error"),
            ("static:margin=2", None, "ok"), ("acc", None, "ok"), ("cacc", None, "ok"), ("mpc", None, "ok"),
            ("cacc_fallback", None, "ok"), ("bogus_baseline", "bogus_baseline", "error")):
        add(f"baseline:{spec}", field, want, spec=spec)
    for label, dt, want in (("-1", -1.0, "error"), ("nan", NAN, "error"), ("str", "0.1", "error"), ("None", None, "error"),
                            ("0", 0.0, "error")):
        add(f"baseline:cacc_dt={label}", "dt", want, spec="cacc", dt=dt)
    return A


def hyper_attempts():
    A = []

    def add(name, field, want, **kw):
        A.append(("hyper", name, "r_train", kw, field, want))

    for label, hp, field in (
            ("unknown_key", {"foo": 1}, "foo"), ("typo_key", {"learning_rte": 1e-3}, "learning_rte"),
            ("net_arch_str", {"policy_kwargs": {"net_arch": "big"}}, "net_arch"),
            ("net_arch_zero", {"policy_kwargs": {"net_arch": [0]}}, "net_arch"),
            ("net_arch_float", {"policy_kwargs": {"net_arch": [8.5]}}, "net_arch"),
            ("net_arch_bad_key", {"policy_kwargs": {"net_arch": {"pi": [8], "bogus": [8]}}}, "net_arch"),
            ("n_steps_str", {"n_steps": "64"}, "n_steps"), ("n_steps_0", {"n_steps": 0}, "n_steps"),
            ("n_steps_1_one_env", {"n_steps": 1}, "n_steps"), ("n_steps_float", {"n_steps": 1.5}, "n_steps"),
            ("n_steps_huge", {"n_steps": 10**13}, "n_steps"), ("gamma_nan", {"gamma": NAN}, "gamma"),
            ("gamma_above", {"gamma": 1.5}, "gamma"), ("gamma_str", {"gamma": "0.99"}, "gamma"),
            ("lr_negative", {"learning_rate": -1}, "learning_rate"), ("lr_zero", {"learning_rate": 0}, "learning_rate"),
            ("lr_nan", {"learning_rate": NAN}, "learning_rate"), ("lr_word", {"learning_rate": "fast"}, "learning_rate"),
            ("lr_lin_bad", {"learning_rate": "lin_abc"}, "learning_rate"), ("lr_lin_neg", {"learning_rate": "lin_-1"}, "learning_rate"),
            ("lr_bool", {"learning_rate": True}, "learning_rate"), ("batch_float", {"batch_size": 1.5}, "batch_size"),
            ("batch_0", {"batch_size": 0}, "batch_size"), ("batch_None", {"batch_size": None}, "batch_size"),
            ("n_epochs_0", {"n_epochs": 0}, "n_epochs"), ("clip_range_0", {"clip_range": 0}, "clip_range"),
            ("clip_range_lin_0", {"clip_range": "lin_0"}, "clip_range"), ("ent_coef_negative", {"ent_coef": -1}, "ent_coef"),
            ("ent_coef_auto_ppo", {"ent_coef": "auto"}, "ent_coef"), ("vf_coef_negative", {"vf_coef": -1}, "vf_coef"),
            ("max_grad_norm_0", {"max_grad_norm": 0}, "max_grad_norm"), ("target_kl_0", {"target_kl": 0}, "target_kl"),
            ("gae_lambda_2", {"gae_lambda": 2}, "gae_lambda"), ("use_sde_str", {"use_sde": "yes"}, "use_sde"),
            ("sde_sample_freq_0", {"sde_sample_freq": 0}, "sde_sample_freq"),
            ("clip_obs_negative", {"normalize": {"clip_obs": -1}}, "clip_obs"), ("clip_obs_0", {"normalize": {"clip_obs": 0}}, "clip_obs"),
            ("norm_obs_str", {"normalize": {"norm_obs": "yes"}}, "norm_obs"), ("normalize_str", {"normalize": "yes"}, "normalize"),
            ("normalize_unknown", {"normalize": {"bogus": 1}}, "bogus"), ("normalize_gamma_0", {"normalize": {"gamma": 0}}, "gamma"),
            ("normalize_epsilon_0", {"normalize": {"epsilon": 0}}, "epsilon"),
            ("clip_reward_nan", {"normalize": {"clip_reward": NAN}}, "clip_reward"), ("normalize_int", {"normalize": 1}, "normalize"),
            ("normalize_None", {"normalize": None}, "normalize"), ("policy_cnn", {"policy": "CnnPolicy"}, "policy"),
            ("policy_kwargs_str", {"policy_kwargs": "x"}, "policy_kwargs"),
            ("policy_kwargs_unknown", {"policy_kwargs": {"bogus": 1}}, "bogus"),
            ("activation_swish", {"policy_kwargs": {"activation_fn": "swish"}}, "activation_fn"),
            ("log_std_init_100", {"policy_kwargs": {"log_std_init": 100}}, "log_std_init"),
            ("ortho_init_str", {"policy_kwargs": {"ortho_init": "yes"}}, "ortho_init"),
            ("policy_io_obs_scaling", {"policy_io": {"obs_scaling": "bogus"}}, "obs_scaling"),
            ("policy_io_action_scale_0", {"policy_io": {"action_scale": 0}}, "action_scale"),
            ("policy_io_action_scale_str", {"policy_io": {"action_scale": "x"}}, "action_scale"),
            ("policy_io_unknown", {"policy_io": {"bogus": 1}}, "bogus"), ("policy_io_columns", {"policy_io": {"columns": ["bogus"]}}, "columns"),
            ("policy_io_deadzone_1", {"policy_io": {"deadzone": 1}}, "deadzone"),
            ("policy_io_residual_acc", {"policy_io": {"residual": "acc"}}, "residual"),
            ("policy_io_str", {"policy_io": "x"}, "policy_io"),
            ("scenario_randomization_str", {"scenario_randomization": "bogus"}, "scenario_randomization"),
            ("scenario_randomization_unknown", {"scenario_randomization": {"bogus": 1}}, "bogus"),
            ("scenario_randomization_negative", {"scenario_randomization": {"brake": -1}}, "brake"),
            ("scenario_randomization_zero", {"scenario_randomization": {"brake": 0}}, "scenario_randomization"),
            ("scenario_randomization_int", {"scenario_randomization": 5}, "scenario_randomization"),
            ("env_kwargs_str", {"env_kwargs": "x"}, "env_kwargs"), ("env_kwargs_nan", {"env_kwargs": {"tau": NAN}}, "tau"),
            ("env_kwargs_n_trucks_1", {"env_kwargs": {"n_trucks": 1}}, "n_trucks"),
            ("env_kwargs_unknown", {"env_kwargs": {"bogus": 1}}, "bogus"), ("n_envs_0", {"n_envs": 0}, "n_envs"),
            ("noise_type_bogus", {"noise_type": "bogus"}, "noise_type"), ("train_freq_on_ppo", {"train_freq": 1}, "train_freq")):
        add(f"ppo:{label}", field, "error", args={"hyperparams": hp, **({"n_envs": None} if label == "n_envs_0" else {})})
    for algo, label, hp, field in (
            ("sac", "buffer_size_0", {"buffer_size": 0}, "buffer_size"), ("sac", "learning_starts_neg", {"learning_starts": -1}, "learning_starts"),
            ("sac", "tau_0", {"tau": 0}, "tau"), ("sac", "train_freq_bad_unit", {"train_freq": [1, "bogus"]}, "train_freq"),
            ("sac", "gradient_steps_0", {"gradient_steps": 0}, "gradient_steps"), ("sac", "ent_coef_auto_x", {"ent_coef": "auto_x"}, "ent_coef"),
            ("td3", "policy_delay_0", {"policy_delay": 0}, "policy_delay"),
            ("td3", "target_policy_noise_neg", {"target_policy_noise": -1}, "target_policy_noise")):
        add(f"{algo}:{label}", field, "error", tiny=False, args={"algo": algo, "hyperparams": {**hp, "policy_kwargs": {"net_arch": [8]}}})
    base = "default:\n  n_steps: 64\n  batch_size: 64\n  n_epochs: 1\n  policy_kwargs: {net_arch: [8]}\n"
    for label, text, field, want in (
            ("alias_bomb", "@bomb", "hp.yml", "error"), ("deep_nesting", "@deep", "hp.yml", "error"),
            ("malformed", "default: [1,\n", "hp.yml", "error"), ("top_level_list", "- 1\n", "hp.yml", "error"),
            ("entry_not_mapping", "default: 5\n", "default", "error"), ("entry_null", "default:\n", "default", "either"),
            ("no_entry", "Other-v0: {n_steps: 64}\n", "default|Thesis", "error"), ("empty", "", "hp.yml", "error"),
            ("python_tag", "@tag", "hp.yml", "error"), ("huge", "@huge", "hp.yml", "error"), ("binary", "@garbage", "hp.yml", "error"),
            ("n_steps_str", base.replace("64\n  b", "'64'\n  b"), "n_steps", "error"),
            ("n_timesteps_str", base + "  n_timesteps: '10'\n", "n_timesteps", "error"),
            ("clip_obs_negative", base + "  normalize: {clip_obs: -1}\n", "clip_obs", "error"),
            ("tab_indent", "default:\n\tn_steps: 64\n", "hp.yml", "error"), ("directory", None, "hp.yml", "error"),
            ("valid", base, None, "ok")):
        args = {"n_timesteps": None} if label == "n_timesteps_str" else {}
        add(f"yaml:{label}", field, want, hp_file=text, args=args, tiny=label != "valid")
    add("yaml:nonexistent", "nope.yml", "error", args={"hyperparams_file": "/nonexistent/nope.yml"})
    return A


def train_attempts():
    A = []

    def add(name, field, want, **kw):
        A.append(("train", name, "r_train", kw, field, want))

    for arg, values in (
            ("n_timesteps", (("0", 0, "error"), ("-5", -5, "error"), ("str", "10", "error"), ("float", 1.5, "error"),
                             ("bool", True, "error"), ("None", None, "error"), ("huge", 10**13, "error"), ("1", 1, "ok"))),
            ("n_envs", (("0", 0, "error"), ("-1", -1, "error"), ("str", "2", "error"), ("float", 2.5, "error"))),
            ("threads", (("0", 0, "error"), ("-1", -1, "error"), ("str", "1", "error"), ("bool", True, "error"))),
            ("seed", (("-1", -1, "error"), ("str", "0", "error"), ("2**40", 2**40, "error"), ("float", 1.5, "error"),
                      ("max", 2**32 - 1, "ok"))),
            ("algo", (("dqn", "dqn", "error"), ("None", None, "error"), ("upper", "PPO", "error"))),
            ("env_id", (("unknown", "PlatoonGym/Bogus-v0", "error"), ("None", None, "error"))),
            ("setup", (("bogus", "bogus", "error"), ("local_on_thesis", "local", "ok"))),
            ("env_kwargs", (("str", "x", "error"), ("nan", {"tau": NAN}, "error"), ("n_trucks_1", {"n_trucks": 1}, "error"),
                            ("unknown", {"bogus": 1}, "error"), ("dt_str", {"dt": "0.1"}, "error"))),
            ("eval_freq", (("negative", -1, "ok"),)), ("eval_episodes", (("negative", -1, "either"),)),
            ("save_freq", (("str", "x", "error"), ("float", 1.5, "error"))),
            ("save_interval_s", (("nan", NAN, "error"), ("str", "x", "error")))):
        for label, v, want in values:
            field = {"env_id": "env|Bogus", "env_kwargs": {"nan": "tau", "n_trucks_1": "n_trucks", "unknown": "bogus",
                                                          "dt_str": "dt"}.get(label, "env_kwargs")}.get(arg, arg)
            add(f"{arg}={label}", field, want, args={arg: v})
    add("log_folder_is_a_file", "log_folder|afile|File exists|Not a directory", "error",
        args={"log_folder": "@file"})
    for label, variant, field in (
            ("nonexistent", {"base": "none"}, "policy|config.yaml|run folder"), ("empty_folder", {"base": "empty"}, "config.yaml|run folder"),
            ("no_checkpoints", {"files": {"checkpoints": None}}, "checkpoint"),
            ("corrupt_config", {"files": {"config.yaml": "algo: [\n"}}, "config.yaml"),
            ("config_lacks_keys", {"config": {"env_id": "@del"}}, "env_id"),
            ("manifest_corrupt", {"files": {"checkpoints/@newest/checkpoint.json": "{"}}, "checkpoint"),
            ("checkpoint_model_garbage", {"files": {"checkpoints/@newest/model.zip": "@garbage"}}, "checkpoint|model.zip"),
            ("tampered_clip_obs", {"config": {"hyperparams.normalize": {"clip_obs": -1}}}, "clip_obs"),
            ("tampered_env_kwargs", {"config": {"env_kwargs.tau": NAN}}, "tau"),
            ("crafted_checkpoint_zip", {"files": {"checkpoints/@newest/model.zip": "@crafted_zip"}, "fix_manifest": True},
             "checkpoint|model.zip")):
        add(f"resume:{label}", field, "either" if label == "crafted_checkpoint_zip" else "error", resume=variant)
    for label, argv, field in (("env_kwargs_not_literal", ["--env-kwargs", "tau:[1,", "-f", "@logs"], "tau|env-kwargs"),
                               ("env_kwargs_no_colon", ["--env-kwargs", "tau", "-f", "@logs"], "tau|env-kwargs"),
                               ("params_str_n_steps", ["-params", "n_steps:'64'", "-f", "@logs"], "n_steps"),
                               ("algo_dqn", ["--algo", "dqn", "-f", "@logs"], "dqn|algo"),
                               ("env_unknown", ["--env", "Bogus-v0", "-f", "@logs"], "Bogus"),
                               ("n_not_int", ["-n", "ten", "-f", "@logs"], "n-timesteps|-n"),
                               ("resume_missing", ["--resume", "/nonexistent/run"], "resume|run")):
        add(f"cli:{label}", field, "error", cli=argv)
    return A


def evaluate_attempts():
    A = []

    def add(name, field, want, args, **kw):
        A.append(("evaluate", name, "r_cli", {"args": args, **kw}, field, want))

    add("policy_unknown", "bogus", "error", ["--policies", "bogus"])
    add("policy_bad_option", "margin", "error", ["--policies", "static_feedback:margin=-1"])
    add("policy_missing_path", "nonexistent", "error", ["--policies", "/nonexistent/policy"])
    add("policy_none", "policies", "error", ["--policies"])
    add("policy_crafted_bare_zip", "trust", "error", ["--policies", "@crafted"])
    add("policy_trained_run", None, "ok", ["--policies", "@run"])
    add("suite_unknown", "bogus|suite", "error", ["--suite", "bogus"])
    add("suite_empty", "suite", "error", ["--suite", ""])
    for label, args, want in (("seeds_str", ["--seeds", "x"], "error"), ("seeds_negative", ["--seeds", "-1"], "error"),
                              ("seeds_huge", ["--seeds", "99999999999999999999999"], "error"), ("seeds_empty", ["--seeds"], "error"),
                              ("seeds_duplicate", ["--seeds", "0", "0"], "either")):
        add(label, "seeds", want, ["--policies", "static_feedback", *args])
    for v in ("1", "0", "-3", "1001", "x"):
        add(f"n_trucks_{v}", "n_trucks|n-trucks", "error", ["--policies", "static_feedback", "--n-trucks", v])
    add("output_is_a_file", "afile|output", "error", ["--policies", "static_feedback", "-o", "@file"])
    add("output_unwritable", "/proc|output|hostile", "error", ["--policies", "static_feedback", "-o", "/proc/hostile_out"])
    add("output_non_empty_no_overwrite", "overwrite|out", "either", ["--policies", "static_feedback"], sentinel=True)
    add("valid_quick_static_feedback", None, "ok", ["--policies", "static_feedback", "cacc"])
    add("sigint_inherited_ignored", None, "ok", ["--policies", "static_feedback", "cacc", "acc", "--suite", "default"],
        sigint="ignored")
    add("sigint_normal", None, "ok", ["--policies", "static_feedback", "cacc", "acc", "--suite", "default"], sigint="normal")
    return A


BUILDERS = {"env": env_attempts, "vec": vec_attempts, "load": load_attempts, "hyper": hyper_attempts,
            "train": train_attempts, "evaluate": evaluate_attempts}


# --- the pass ---------------------------------------------------------------------------------


class _Slot:
    def __init__(self, ctx, work):
        from benchmarks import hostile_pass as me  # the importable module, not __main__
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=me._worker, args=(child, str(work)), daemon=True)
        self.proc.start()
        self.job, self.t0 = None, 0.0

    def kill(self):
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            self.proc.kill()
        self.proc.join(5)


def run_attempts(attempts, jobs, timeout, work, on_result):
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    slots = [_Slot(ctx, work) for _ in range(jobs)]
    todo = collections.deque(range(len(attempts)))
    try:
        while todo or any(s.job is not None for s in slots):
            for s in slots:
                if s.job is None and todo:
                    s.job, s.t0 = todo.popleft(), time.time()
                    _a, _n, fn, kw, field, want = attempts[s.job]
                    s.conn.send((fn, kw, field, want))
            busy = [s for s in slots if s.job is not None]
            ready = mp.connection.wait([s.conn for s in busy], timeout=0.5)
            for k, s in enumerate(slots):
                if s.job is None:
                    continue
                result = None
                if s.conn in ready:
                    try:
                        result = s.conn.recv()
                    except (EOFError, OSError):
                        result = (3, "WorkerDied", f"worker exit code {s.proc.exitcode}", "", round(time.time() - s.t0, 3))
                elif time.time() - s.t0 > timeout:
                    result = (5, "Timeout", f"no result within {timeout} s", "", round(time.time() - s.t0, 3))
                if result is not None:
                    on_result(s.job, result)
                    if result[1] in ("WorkerDied", "Timeout"):
                        s.kill()
                        slots[k] = s = _Slot(ctx, work)
                    s.job = None
    finally:
        for s in slots:
            try:
                s.conn.send(None) if s.job is None else None
            except OSError:
                pass
            s.kill()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=AREAS, action="append", help="run only this area (repeatable)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per attempt (default: %(default)s)")
    parser.add_argument("--match", default=None, help="only attempts whose name contains this")
    parser.add_argument("-o", "--output", default="hostile_pass.json", help="JSON of every attempt (default: %(default)s)")
    args = parser.parse_args(argv)
    sys.path.insert(0, os.path.abspath("."))
    areas = args.only or list(AREAS)
    attempts = [a for area in areas for a in BUILDERS[area]() if args.match is None or args.match in a[1]]
    work = Path(tempfile.mkdtemp(prefix="hostile_pass_"))
    print(f"{len(attempts)} attempts over {', '.join(areas)}; scratch {work}; {args.jobs} jobs, {args.timeout:g} s cap")
    records, started = [], time.time()

    def on_result(i, result):
        area, name, _fn, _kw, field, want = attempts[i]
        outcome, etype, msg, note, secs = result
        records.append({"area": area, "name": name, "outcome": outcome, "label": OUTCOMES[outcome], "exception": etype,
                        "message": msg, "seconds": secs, "expected_name": field, "want": want, "note": note})
        flag = "" if outcome in (1, 2) else "  <--"
        print(f"[{len(records):4d}/{len(attempts)}] {outcome} {area:8s} {name[:60]:60s} {secs:6.2f}s {etype} "
              f"{(msg or note)[:70]}{flag}", flush=True)

    partial = False
    try:
        if {"load", "train", "evaluate"} & set(areas):
            fixture = []
            run_attempts([("setup", "fixture", "r_fixture", {}, None, "ok")], 1, 600, work, lambda i, r: fixture.append(r))
            if fixture[0][0] != 2:
                print(f"fixture failed: {fixture[0]} (see {work}/worker_*.log)")
                return 1
        run_attempts(attempts, args.jobs, args.timeout, work, on_result)
    except KeyboardInterrupt:
        partial = True
        print("\ninterrupted: writing what is done")
    counts = collections.Counter((r["area"], r["outcome"]) for r in records)
    print(f"\n{'area':10s}" + "".join(f"{k:>8d}" for k in OUTCOMES) + "   total")
    for area in [*areas, "all"]:
        row = [sum(v for (a, o), v in counts.items() if o == k and area in (a, "all")) for k in OUTCOMES]
        print(f"{area:10s}" + "".join(f"{v:8d}" for v in row) + f"{sum(row):8d}")
    print("  " + ", ".join(f"{k}: {v}" for k, v in OUTCOMES.items()))
    refused = [r["name"] for r in records if r["outcome"] == 1 and r["want"] == "ok"]
    if refused:
        print(f"valid inputs refused with a clear error: {', '.join(refused)}")
    Path(args.output).write_text(json.dumps({"partial": partial, "seconds": round(time.time() - started, 1),
                                             "outcomes": OUTCOMES, "attempts": records}, indent=1, default=str) + "\n")
    print(f"{len(records)} attempts in {time.time() - started:.0f} s -> {args.output}")
    shutil.rmtree(work, ignore_errors=True)
    return 130 if partial else 0


if __name__ == "__main__":
    raise SystemExit(main())
