"""Bad input said in one line: every numeric setting checked for finiteness and its range in
one place (shaper.usage.check_settings, called by each stage's config), and the scripts' one
way out."""

import errno
import math
import numbers

import pytest

from shaper import evaluate, render, settings, usage

NON_FINITE = (math.inf, -math.inf, math.nan)


def _numeric(value) -> bool:
    items = value if isinstance(value, tuple) else (value,)
    return bool(items) and all(isinstance(v, numbers.Real) and not isinstance(v, bool)
                               for v in items)


NUMERIC = [n for n in settings.NAMES if _numeric(settings.default_of(n))]


def test_every_numeric_setting_is_declared():
    # Each setting is declared once, in its stage (usage.setting), with its help; each numeric
    # one with a range, so that none is left checked for finiteness alone.
    assert len(NUMERIC) > 30
    unhelped = [n for n in settings.NAMES if not settings.declaration(n).metadata.get("help")]
    assert unhelped == []
    undeclared = [n for n in NUMERIC if settings.declaration(n).metadata["range"] is None
                  and n != "curriculum.schedule"]   # its own check: whole numbers >= 1
    assert undeclared == []


@pytest.mark.parametrize("name", NUMERIC)
def test_non_finite_settings_are_refused_naming_the_value(name):
    default = settings.default_of(name)
    flag = "--" + settings.short_name(name).replace("_", "-")
    for bad in NON_FINITE:
        value = tuple(bad for _ in default) if isinstance(default, tuple) else bad
        with pytest.raises(settings.UsageError, match=f"^{flag}=.*: (each )?must be"):
            settings.RunConfig.of(**{name: value})


@pytest.mark.parametrize("name, value, valid", [
    ("gravity", math.inf, "--gravity=inf: must be a finite number >= 0 m/s^2"),
    ("learning_rate", math.inf, "--learning-rate=inf: must be in (0, 100]"),
    ("final_learning_rate", math.inf, "--final-learning-rate=inf: must be in (0, 100]"),
    ("learning_rate_end", -0.1, "--learning-rate-end=-0.1: must be in (0, 100]"),
    ("decay_generations", 0, "--decay-generations=0: must be an integer in [1, 1,000,000]"),
    ("output_scale", math.inf, "--output-scale=inf: must be in [0, 100] rad/s"),
    ("episode_steps", 10**9, "--episode-steps=1000000000: must be an integer in [1, 432,000]"),
    ("substeps", 10**9, "--substeps=1000000000: must be an integer in [1, 100]"),
    ("hidden", (10**6,), "--hidden=(1000000,): each must be an integer in [1, 4,096]"),
    ("threads", 10**10, "--threads=10000000000: must be an integer in [0, 4,096]"),
    ("population", 10**9, "--population=1000000000: must be an integer in [2, 100,000]"),
    # Not "use an even population" (openes's pairs): the range comes first.
    ("population", -5, "--population=-5: must be an integer in [2, 100,000]"),
])
def test_absurd_sizes_are_refused_with_their_bound(name, value, valid):
    with pytest.raises(settings.UsageError) as e:
        settings.preset_config("defend").replace(**{name: value})
    assert str(e.value).startswith(valid), e.value


def test_evaluation_and_video_settings_are_checked_alike():
    with pytest.raises(ValueError, match=r"^episode_steps=1000000000: must be an integer in \[1, 432,000\]"):
        evaluate.EvalConfig(episode_steps=10**9)
    evaluate.EvalConfig(episode_steps=None, threads=None)
    with pytest.raises(ValueError, match=r"^flights=inf: must be an integer"):
        evaluate.EvalConfig(flights=math.inf)
    with pytest.raises(ValueError, match=r"^seconds=nan: must be in \(0, 3,600\] s"):
        render.VideoConfig(seconds=math.nan)
    with pytest.raises(ValueError, match=r"^size=\(8, 360\): each must be an integer in \[16, 7,680\]"):
        render.VideoConfig(size=(8, 360))


def test_script_ends_usage_and_os_errors_in_one_line(capsys):
    def failing(error):
        @usage.script("x.py")
        def main(argv=None):
            raise error
        return main
    assert failing(settings.UsageError("--gravity=inf: must be in [0, 100]"))() == 2
    assert capsys.readouterr().err == "x.py: error: --gravity=inf: must be in [0, 100]\n"
    full = OSError(errno.ENOSPC, "No space left on device", "/runs/x/checkpoints/latest.npz.tmp")
    assert failing(full)() == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "latest.npz.tmp" in err and "--resume" in err, err
    assert failing(PermissionError(errno.EACCES, "Permission denied", "/ro/run"))() == 2
    assert "'/ro/run': Permission denied" in capsys.readouterr().err


def test_readme_table_of_bad_input_names_tests_that_exist():
    import pathlib
    import re
    root = pathlib.Path(__file__).resolve().parent.parent
    text = (root / "docs" / "training.md").read_text()
    table = text.split("## Bad input and damaged run directories", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "`tests/" in line]
    assert len(rows) >= 12
    for row in rows:
        module = None
        for ref in re.findall(r"`((?:tests/\w+\.py)?)::(\w+)`", row):
            module = ref[0] or module
            source = (root / module).read_text()
            assert f"def {ref[1]}(" in source, (module, ref[1])


@pytest.mark.parametrize("change, said", [
    (dict(hidden=(4096, 4096)), r"--hidden=4096/4096: a network of [\d,]+ weights, at most 1,000,000"),
    (dict(population=100_000, hidden=(2048,)), r"--population=100000 of [\d,]+ weights: the population alone would take [\d.]+ GB"),
    (dict(population=100_000, episodes_per_agent=100), "simulations a generation, at most 1,048,576"),
])
def test_sizes_that_multiply_are_refused_with_what_they_would_take(change, said):
    with pytest.raises(settings.UsageError, match=said):
        settings.preset_config("defend").replace(**change)


def test_a_final_learning_rate_needs_openes_and_a_last_milestone():
    # It is the last milestone's rate: a run of one table has none, the GA steps without one.
    with pytest.raises(settings.UsageError, match=r"^--final-learning-rate=0.01: it is the last "
                                                  r"milestone's, and this run scores one table"):
        settings.preset_config("defend").replace(final_learning_rate=0.01)
    with pytest.raises(settings.UsageError, match=r"^--final-learning-rate=0.01: only openes .*'ga'"):
        settings.preset_config("paper").replace(final_learning_rate=0.01)
    two = settings.preset_config("goal_strict_cpu")
    assert two.replace(final_learning_rate=None).strategy.final_learning_rate is None
    assert two.replace(final_learning_rate=0.02).strategy.final_learning_rate == 0.02
    # A falling rate (--learning-rate-end) and a final one are two schedules: one of them.
    with pytest.raises(settings.UsageError, match=r"^--learning-rate-end=0.01: .*--final-learning-"
                                                  r"rate=0.01\): give one of them$"):
        two.replace(learning_rate_end=0.01)
    assert settings.preset_config("gpu").replace(learning_rate_end=0.01).strategy.decay_generations == 30
