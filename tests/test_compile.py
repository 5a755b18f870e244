"""`compile`: torch.compile of the world-model and actor-critic losses.

aot_eager traces the same graphs inductor compiles (the buffers they update in place, the
random draws, the guards that decide when to retrace) but runs torch's own kernels, so a
compiled update must equal an eager one bit for bit; inductor's fused kernels differ from eager
by float rounding only (`learner.bench --runs full,compiled` reports the gap; its compiling
takes minutes on these CPUs, too long for this suite).
"""

import pytest
import torch

from cdreamer.report import SPEED_ONLY
from learner.config import config_changes, from_snapshot, load
from tests.test_learner_model import make_agent, make_batch


def _updates(compile: str, *presets: str) -> tuple[list[dict], dict]:
    agent = make_agent("grid", *presets, overrides=[f"compile={compile}"])
    torch.manual_seed(1)
    # the last batch is smaller, so the graphs are retraced with a dynamic batch size
    metrics = [agent.update(make_batch("grid", b=b, t=8, seed=i))
               for i, b in enumerate((3, 3, 2))]
    return metrics, agent.state_dict()


@pytest.mark.parametrize("presets", [("dreamerv3",), ("dreamerv2", "p2e")])
def test_compiled_updates_equal_eager_ones_bit_for_bit(presets):
    eager, eager_state = _updates("none", *presets)
    compiled, compiled_state = _updates("aot_eager", *presets)
    assert compiled == eager
    assert compiled_state.keys() == eager_state.keys()  # checkpoints load either way
    assert all(torch.equal(compiled_state[k], v) for k, v in eager_state.items())


def test_compile_takes_only_its_named_backends():
    with pytest.raises(ValueError, match=r"compile: invalid value 'fast'.*'aot_eager'"):
        load(["dreamerv3"], ["compile=fast"])
    with pytest.raises(ValueError, match=r"compile: expected str, got True; choose from"):
        load(["dreamerv3"], ["compile=true"])  # its meaning before it named a backend


def test_a_run_saved_when_compile_was_a_flag_still_resumes_and_reports_with_the_rest():
    old = load(["minigrid3-cpu"]).to_dict()
    for flag, backend in ((False, "none"), (True, "inductor")):
        assert from_snapshot({**old, "compile": flag}).compile == backend
    compiled = load(["minigrid3-cpu"], ["compile=inductor"]).to_dict()
    assert config_changes(old, compiled) == ["compile: 'none' -> 'inductor'"]
    assert config_changes(old, compiled, ignore=SPEED_ONLY) == []  # one method in a report
