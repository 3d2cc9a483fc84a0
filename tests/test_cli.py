"""The command line and the run record of `cbfrl reproduce table1` on a tiny budget."""

import json
import os
import subprocess
import sys

import pytest

from cbfrl import records, report, runs
from cbfrl.__main__ import main


def test_reproduce_table1_tiny_budget_writes_record_curves_and_figure(tmp_path, capsys):
    out = tmp_path / "t1"
    code = main(
        ["reproduce", "table1", "--seeds", "2", "--out", str(out), "--agent.episodes", "30", "--last-evals", "2"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "Table 1" in printed and "[0.938 ± 0.006]" in printed  # the paper's numbers beside ours
    assert "ours [paper]" in printed  # the title says which the brackets are (no markup eats it)
    record = records.read_record(out / "record.json")
    assert record["config"]["agent"]["episodes"] == 30 and record["seeds"] == [0, 1]
    for case in ("(a)", "(b)", "(c)"):
        projected = record["results"][case]["projected"]
        assert projected["spi"] == [100.0, 100.0] and projected["violations"] == [0, 0]
        assert len(projected["ner_curve"]) == 2 and len(projected["ner_curve"][0]) == 3
    lines = (out / "curves.csv").read_text().splitlines()
    assert lines[0] == "case,variant,seed,episode,ner" and len(lines) == 1 + 3 * 3 * 2 * 3
    assert (out / "figure1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # every seed of every cell is an ordinary run directory whose rows are the record's curves,
    # so `cbfrl report` reads the table's folder; finished, and not a `cbfrl train` run to extend
    data = report.load_runs([out])
    assert len(data) == 3 * 3 * 2 and all(r.finished and r.run.algo == "qlearning" for r in data)
    for r in data:
        case = ("(a)", "(b)", "(c)")[int(r.run.env[-1]) - 1]
        assert [row["ner"] for row in r.rows] == record["results"][case][r.run.variant]["ner_curve"][r.run.seed]
        assert sum(row["cost"] for row in r.rows) == record["results"][case][r.run.variant]["violations"][r.run.seed]
    assert main(["report", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert all(f"| qlearning | MDP-{i} | {v} | 2 |" in text for i in (1, 2, 3) for v in ("vanilla", "projected"))
    with pytest.raises(ValueError, match="reproduce table1"):
        runs.extend(data[0].run.dir, 1000)


def test_bad_arguments_and_help():
    assert main(["--help"]) == 0
    assert main(["nonsense"]) == 2
    with pytest.raises(SystemExit):
        main(["reproduce", "table1", "--seeds", "0"])  # ValueError from the config → tyro exits
    with pytest.raises(SystemExit):
        main(["reproduce", "table2", "--tasks", "Pendulum-v1"])
    proc = subprocess.run([sys.executable, "-m", "cbfrl", "--help"], capture_output=True, text=True, check=True)
    assert "reproduce" in proc.stdout


def test_resume_and_eval_flags_are_parsed_as_every_commands_are(tmp_path, capsys):
    """``cbfrl train --resume`` and ``cbfrl eval`` parse their flags like the other commands (tyro):
    bad values exit with tyro's message, contradictions and unknown run folders are named."""
    assert main(["train", "--resume", str(tmp_path / "none")]) == 2
    assert "has no config.json: not a run directory" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--total-steps", "5", "--iterations", "3"]) == 2
    assert "one budget flag extends a run, got ['iterations', 'total_steps']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--resume", str(tmp_path), "--total-steps", "many"])
    assert main(["eval", str(tmp_path), "--filter", "--no-filter"]) == 2
    assert "--filter and --no-filter contradict each other" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", str(tmp_path), "--episodes", "two"])
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert "(default: as the run deploys it)" in capsys.readouterr().out


def test_record_format_is_checked(tmp_path):
    path = tmp_path / "r.json"
    records.write_record(path, "x", {"a": 1})
    assert records.read_record(path)["a"] == 1
    path.write_text(json.dumps({"format": records.RECORD_FORMAT, "version": 99}))
    with pytest.raises(ValueError, match="version"):
        records.read_record(path)
    path.write_text("{}")
    with pytest.raises(ValueError, match="not a cbfrl run record"):
        records.read_record(path)
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files behind
    # the file has an ordinary new file's mode (the temporary file's 0600 would hide runs from
    # collaborators), in a process with a group-readable umask
    script = "import os, sys; os.umask(0o022); from cbfrl import records; records.write_atomic(sys.argv[1], b'x')"
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "shared.txt")], check=True)
    assert (tmp_path / "shared.txt").stat().st_mode & 0o777 == 0o644


def test_reproduce_table2_tiny_budget_writes_record_curves_and_figure(tmp_path):
    """In a fresh process, as a user runs it (float32; this test session runs float64); one row of
    the table (Acrobot; CartPole's training is covered in test_dqn.py) to keep the suite short."""
    out = tmp_path / "t2"
    args = ["reproduce", "table2", "--seeds", "1", "--steps-scale", "0.02", "--last-evals", "2", "--out", str(out)]
    args += ["--tasks", "Acrobot-v1"]
    proc = subprocess.run([sys.executable, "-m", "cbfrl", *args], capture_output=True, text=True, check=True)
    printed = proc.stdout
    assert "Table 2" in printed and "[0.742 ± 0.025]" in printed and "false-safe" in printed
    record = records.read_record(out / "record.json")
    assert record["experiment"] == "table2" and record["seeds"] == [0]
    assert list(record["results"]) == ["(c)"]
    for case in ("(c)",):
        for variant in ("vanilla", "projected", "ensembled"):
            r = record["results"][case][variant]
            assert len(r["ner_curve"]) == 1 and len(r["ner_curve"][0]) == 10
            assert 0 <= r["spi"][0] <= 100
        assert (
            record["results"][case]["projected"]["violations"][0]
            <= record["results"][case]["projected"]["empty_safe_set_steps"][0]
        )
        assert 0 <= record["classifier"][case]["false_safe_rate"] <= 1
    assert record["agents"]["Acrobot-v1"]["ensembled"]["ensemble"] == 5
    lines = (out / "curves.csv").read_text().splitlines()
    assert lines[0] == "case,variant,seed,step,ner,return" and len(lines) == 1 + 3 * 10
    assert (out / "figure2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = {r.run.variant: r for r in report.load_runs([out])}  # the table's runs, one seed each
    assert sorted(data) == ["ensembled", "projected", "vanilla"] and all(
        r.run.env == "Acrobot-v1" for r in data.values()
    )
    for variant, r in data.items():
        assert [row["ner"] for row in r.rows] == record["results"]["(c)"][variant]["ner_curve"][0]
        assert r.run.config.ensemble_target == record["agents"]["Acrobot-v1"][variant]["ensemble_target"]


def test_table2s_unconstrained_tasks_are_the_tasks_without_their_barriers():
    """The unconstrained column's run directories name tasks that rebuild it: the task without
    its barrier (every action safe), stored as an import path."""
    import jax

    from cbfrl import tasks
    from cbfrl.algos import dqn
    from cbfrl.experiments import table2

    for name, path in table2.UNCONSTRAINED.items():
        built = tasks.make_task(dqn.ALGORITHM, path)
        assert built.name == name and built.obs_dim == dqn.ALGORITHM.tasks[name]().obs_dim
        state = built.reset(jax.random.key(0))
        assert (built.violation(state) <= 0).all()


def test_table2_columns_map_to_their_agents():
    """--unconstrained and --compare-targets add cells; each column's agent is the task's settings
    with the column's variant and target rule; the budget scales in whole training phases."""
    from cbfrl.experiments import table2

    cfg = table2.Table2(unconstrained=True, compare_targets=True, steps_scale=0.5)
    assert cfg.columns() == (
        "vanilla", "projected", "ensembled", "unconstrained",
        "ensembled-min", "ensembled-pair", "ensembled-mean", "ensembled-online",
    )  # fmt: skip
    assert table2.Table2().columns() == table2.VARIANTS
    base = table2.AGENTS["CartPole-v1"]
    pair = cfg.agent("CartPole-v1", "ensembled-pair")
    assert (pair.variant, pair.ensemble_target, pair.lr, pair.gradient_steps) == ("ensembled", "pair", base.lr, 128)
    assert cfg.agent("CartPole-v1", "unconstrained").variant == "vanilla"
    assert cfg.agent("CartPole-v1", "ensembled").ensemble_target == "mean"
    online = cfg.agent("CartPole-v1", "ensembled-online")
    assert (online.ensemble_select, online.ensemble_target) == ("online", "mean")
    assert cfg.agent("CartPole-v1", "ensembled").ensemble_select == "target"
    half = cfg.agent("MountainCar-v0", "projected")
    assert half.eval_every == 7_200 and half.total_steps == 72_000 and half.eval_every % half.train_freq == 0


def test_config_errors_name_the_field_and_its_rule(capsys, tmp_path):
    assert main(["train", "dqn", "--eval-every", "10", "--train-freq", "4", "--runs", str(tmp_path)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err == "cbfrl train: invalid Config: eval_every must be a positive multiple of train_freq = 4 (got 10)"
    assert main(["sweep", "ppo", "--minibatches", "3", "--out", str(tmp_path / "s")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "minibatches must be a divisor of n_envs × n_steps = 1024 (got 3)" in err
    assert not (tmp_path / "s").exists()  # nothing started


def test_help_texts_are_plain_and_complete(capsys):
    """No Sphinx markup in `cbfrl train`/`sweep`/`reproduce` help, one default for --name, a help for every
    flag, and `cbfrl train --help` names --resume and how a run is extended."""
    tables = [["reproduce", f"table{i}", "--help"] for i in (1, 2, 3, 4)]
    for argv in (["train", "dqn", "--help"], ["train", "ppo", "--help"], ["sweep", "dqn", "--help"], *tables):
        with pytest.raises(SystemExit):
            main(argv)
        text = capsys.readouterr().out
        assert "``" not in text and ":func:" not in text and ":class:" not in text, argv
    import re

    for algo in ("dqn", "ppo", "qlearning"):  # every flag has its help
        with pytest.raises(SystemExit):
            main(["train", algo, "--help"])
        lines = [line.strip("│ ").strip() for line in capsys.readouterr().out.splitlines()]
        for i, line in enumerate(lines):
            if not re.match(r"--[a-z]", line):
                continue
            parts = re.split(r"\s{2,}", line, maxsplit=1)  # the flag and its metavar, then its help
            text = parts[1] if len(parts) > 1 else lines[i + 1]
            assert text and not text.startswith("(default"), f"cbfrl train {algo}: {parts[0]} has no help"
    with pytest.raises(SystemExit):
        main(["train", "dqn", "--help"])
    raw = capsys.readouterr().out
    text = " ".join(raw.split())
    assert text.count("(default: <algo>-<env>-<safety>[-shield]-s<seed>)") == 1 and "(default: None)" not in text
    for flag in ("--eps-start", "--eps-end"):
        assert "ε" in next(line for line in raw.splitlines() if flag in line), flag
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "cbfrl train --resume runs/<name>" in text and "--total-steps N" in text


def _cache_env(tmp_path, **extra) -> dict:
    """The environment of a user's shell: no JAX cache of the test suite's, a cache home of its own."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "CBFRL_TEST_CACHE_OWNER")}
    return env | {"XDG_CACHE_HOME": str(tmp_path / "home-cache")} | extra


def test_cli_keeps_compiled_programs_in_the_users_cache_unless_told_not_to(tmp_path):
    """`cbfrl train` writes its compiled programs into <cache home>/cbfrl/xla/<machine> (mode 0700:
    the cache is code), and a second run of the same settings reads every one of them;
    `--no-compilation-cache` writes nothing; CBFRL_COMPILATION_CACHE=off or =DIR turn it off or
    move it."""
    flags = ["--total-steps", "1000", "--eval-every", "500", "--learning-starts", "100", "--hidden", "16"]

    def train(name, *pre):
        cmd = [sys.executable, "-m", "cbfrl", *pre, "train", "dqn", *flags, "--runs", str(tmp_path), "--name", name]
        done = subprocess.run(cmd, capture_output=True, text=True, env=_cache_env(tmp_path))
        assert done.returncode == 0, done.stderr

    root = tmp_path / "home-cache" / "cbfrl" / "xla"
    train("off", "--no-compilation-cache")
    assert not root.exists()
    train("first")
    (machine,) = root.iterdir()
    assert machine.stat().st_mode & 0o777 == 0o700
    entries = {p.name for p in machine.iterdir() if p.name.endswith("-cache")}
    assert entries  # the run's block, at least

    def read_at() -> dict:  # JAX stamps an entry's -atime file when it reads the entry
        return {p.name: p.read_bytes() for p in machine.iterdir() if p.name.endswith("-atime")}

    before = read_at()
    train("second")
    after = read_at()
    assert entries <= {p.name for p in machine.iterdir() if p.name.endswith("-cache")}
    assert all(after[name] != stamp for name, stamp in before.items())  # every entry was read again

    def enabled(setting: str) -> str:
        code = "from cbfrl import cache; print(cache.enable())"
        env = _cache_env(tmp_path, CBFRL_COMPILATION_CACHE=setting)
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env).stdout.strip()

    assert enabled("off") == "None"
    assert enabled(str(tmp_path / "mine")) == str(tmp_path / "mine") and (tmp_path / "mine").is_dir()


def test_one_thread_schedule_sets_the_flag_once(monkeypatch):
    """XLA_FLAGS gains the scheduler flag, keeps what it had, and a flag the user set wins."""
    from cbfrl import cache

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert cache.one_thread_schedule()
    flags = os.environ["XLA_FLAGS"].split()
    assert flags == ["--xla_cpu_enable_fast_math=false", f"--{cache.SCHEDULE_FLAG}=false"]
    assert not cache.one_thread_schedule() and os.environ["XLA_FLAGS"].split() == flags  # once
    monkeypatch.setenv("XLA_FLAGS", f"--{cache.SCHEDULE_FLAG}=true")
    assert not cache.one_thread_schedule() and os.environ["XLA_FLAGS"] == f"--{cache.SCHEDULE_FLAG}=true"
    monkeypatch.delenv("XLA_FLAGS")
    assert cache.one_thread_schedule() and os.environ["XLA_FLAGS"] == f"--{cache.SCHEDULE_FLAG}=false"


def test_a_step_budget_asked_of_ppo_names_its_own_budget_flag(capsys):
    """``cbfrl train ppo --total-timesteps`` (SB3's name) is refused naming PPO's budget, not a DQN
    flag under another command; an unknown flag is suggested only among the algorithm's own."""
    assert main(["train", "ppo", "--total-timesteps", "10"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err == (
        "cbfrl train: ppo has no --total-timesteps: its budget is --iterations of n_envs × n_steps "
        "environment steps each (1024 by default)"
    )
    assert main(["train", "qlearning", "--total-steps=5"]) == 2
    assert "its budget is --episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "ppo", "--buffer-size", "10"])  # a DQN flag
    err = capsys.readouterr().err
    assert "--buffer-size" in err and "dqn" not in err and "cbfrl train ppo --help" in err
