"""Bad config values are one line naming the key, the value and what is valid, before any work starts."""
import pytest

from bench.core.config import ConfigError, check_ranges, check_type
from bench.experiments import maze2d, vip


@pytest.mark.parametrize("override,message", [
    ("train.steps=-5", "train.steps=-5: must be ≥ 0"),
    ("train.steps=1.5", "train.steps=1.5: expected an integer"),
    ("train.steps=abc", "train.steps=abc: expected an integer like .* got a string"),
    ("train.batch_size=0", "train.batch_size=0: must be ≥ 1"),
    ("model.hidden=[128,128", r"model.hidden=\[128,128: expected a JSON list .*not valid JSON"),
    ("model.hidden=[1.5,2]", r"model.hidden=\[1.5,2\]: expected a JSON list"),
    ("eval.episodes=0", "eval.episodes=0: must be ≥ 1"),
    ("threads=0", "threads=0: must be ≥ 1"),
    ('eval.protocols=["single"]', "eval.protocols: unknown protocol 'single'; valid: single_goal"),
    ("eval.protocols=[bogus]", r"eval.protocols=\[bogus\]: expected a JSON list of protocols like \[\"single_goal\"\] "
                               r"\(quote each protocol\)"),
    ("optim.lr=-1", "optim.lr=-1: a learning rate must be a positive number"),
    ("optim.lr=0", "optim.lr=0: a learning rate must be a positive number"),
    ("model.hidden=[]", r"model.hidden=\[\]: layer widths must be a non-empty list of positive integers"),
    ("model.hidden=[256,0]", r"model.hidden=\[256, 0\]: layer widths must be a non-empty list"),
    ("logger.backend=mlflow", "logger.backend=mlflow: valid: csv"),
    ("device=tpu", "device=tpu: valid: cpu"),
])
def test_bad_maze_values_are_one_line_errors(override, message):
    with pytest.raises(ConfigError, match=message) as info:
        maze2d.resolve("gcbc", "umaze", "smoke", 0, [override])
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("resolve,override,message", [
    (lambda o: vip.resolve("vip_rwr", "reach", "smoke", 0, o), "repr.lr=0", "repr.lr=0: a learning rate"),
    (lambda o: vip.resolve("vip_bc", "reach", "smoke", 0, o), "policy.hidden=[]", r"policy.hidden=\[\]: layer widths"),
    (lambda o: _nav().resolve("plan2vec", "tiny", "smoke", 0, o), "optim.lr=-1", "optim.lr=-1: a learning rate"),
    (lambda o: _nav().resolve("plan2vec", "tiny", "smoke", 0, o), "local_metric.hidden=[16,-1]",
     r"local_metric.hidden=\[16, -1\]: layer widths"),
    (lambda o: _value_recovery().resolve("mc_qrl", "mountaincar", "smoke", 0, o), "optim.critic_lr=0",
     "optim.critic_lr=0: a learning rate"),
])
def test_learning_rates_and_widths_of_every_table_are_checked(resolve, override, message):
    with pytest.raises(ConfigError, match=message) as info:
        resolve([override])
    assert "\n" not in str(info.value)


def _nav():
    from bench.experiments import nav
    return nav


def _value_recovery():
    from bench.experiments import value_recovery
    return value_recovery


def test_negative_seed_and_cuda_without_cuda():
    with pytest.raises(ConfigError, match="seed=-1: must be ≥ 0"):
        maze2d.resolve("gcbc", "umaze", "smoke", -1)
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="device=cuda: this torch build sees no CUDA device"):
            maze2d.resolve("gcbc", "umaze", "smoke", 0, ["device=cuda"])


def test_good_values_pass_and_numbers_accept_integers():
    cfg = maze2d.resolve("gcbc", "umaze", "smoke", 0, ["train.steps=0", "sampler.success_radius=1"])
    assert cfg["train"]["steps"] == 0 and cfg["sampler"]["success_radius"] == 1


@pytest.mark.parametrize("override,message", [("policy.steps=-3", "policy.steps=-3: must be ≥ 0"),
                                              ("repr.steps=1.5", "repr.steps=1.5: expected an integer"),
                                              ("eval.envs=0", "eval.envs=0: must be ≥ 1")])
def test_bad_vip_values_are_one_line_errors(override, message):
    with pytest.raises(ConfigError, match=message):
        vip.resolve("vip_rwr", "reach", "smoke", 0, [override])


def test_cli_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    from bench.cli import main

    out = tmp_path / "r.json"
    assert main(["train", "--method", "gcbc", "--column", "umaze", "--profile", "smoke", "--set", "train.steps=-5",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: train.steps=-5: must be ≥ 0"] and not out.exists()


def test_type_and_range_checks_themselves():
    check_type("a", "3", 3, 1)
    check_type("a", "3", 3, 1.0)
    check_type("a", "null", None, None)
    with pytest.raises(ConfigError, match="expected true / false"):
        check_type("a", "1", 1, True)
    with pytest.raises(ConfigError, match="expected a number"):
        check_type("a", "true", True, 0.5)
    check_ranges({"x": {"y": 5}}, {"x.y": (0, 10), "missing.key": (0, 1)})
    with pytest.raises(ConfigError, match=r"x.y=11: must be in \[0, 10\]"):
        check_ranges({"x": {"y": 11}}, {"x.y": (0, 10)})


def test_every_table_states_its_precision_and_the_run_skeleton_applies_it(tmp_path):
    """TF32 is a config value (torch's defaults, which the authors' code runs with), set by the one run skeleton."""
    import torch

    from bench.core.config import PRECISION
    from bench.core.run import execute
    from bench.experiments import maze2d, nav, value_recovery, vip

    for resolved in (maze2d.resolve("gcbc", "umaze", "quick"), vip.resolve("vip_rwr", "reach", "quick"),
                     nav.resolve("sptm", "tiny", "quick"), value_recovery.resolve("mc_qrl", "mountaincar", "quick")):
        assert resolved["precision"] == PRECISION == {"matmul_tf32": False, "cudnn_tf32": True}
    cfg = maze2d.resolve("gcbc", "umaze", "smoke", 0, ["precision.matmul_tf32=true", "precision.cudnn_tf32=false"])
    seen = {}

    def body(run, quiet):
        seen["flags"] = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)

    before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    try:
        assert execute(cfg, tmp_path / "r.json", body, "cpu")["status"] == "ok"
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before
    assert seen["flags"] == (True, False)
