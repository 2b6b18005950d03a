"""Nothing the planners or the losses compute falls back to the CPU silently.

On a CPU-only machine a tensor created without ``device=`` looks fine and breaks (or silently runs on the CPU) on a
GPU. Every tensor factory call made while a policy plans and while a loss runs forward and backward is intercepted;
those made from the package without an explicit device are listed. Only the replay-data indexing is exempt: the
buffer lives on the CPU, its index tensors are built there, and the gathered batch is moved to the model's device.
"""

import collections
import traceback

import pytest
import torch
from torch.overrides import TorchFunctionMode

from torchrl_cadm.envs import get_task, make_env
from torchrl_cadm.training import resolve_config
from torchrl_cadm.training.fit import fit_model
from torchrl_cadm.training.collection import append_transforms, collect, set_episode_length
from torchrl_cadm.methods import get_method

FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.rand, torch.randn, torch.randint, torch.arange,
             torch.tensor, torch.as_tensor, torch.linspace, torch.eye, torch.randperm}
#: where CPU index tensors over the CPU replay data are made on purpose
EXEMPT = ("data/segments.py", "training/fit.py")


class DefaultDeviceCalls(TorchFunctionMode):
    """Counts the package's tensor-factory calls that leave ``device`` to the default."""

    def __init__(self):
        super().__init__()
        self.calls = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None and not (
                func is torch.as_tensor and args and isinstance(args[0], torch.Tensor)):
            frames = [f for f in traceback.extract_stack()[:-1] if "torchrl_cadm" in f.filename]
            if frames:
                where = frames[-1].filename.split("torchrl_cadm/")[-1]
                if not where.startswith(EXEMPT):
                    self.calls[f"{where}:{frames[-1].lineno} {func.__name__}"] += 1
        return func(*args, **kwargs)


@pytest.mark.parametrize("method", ["cadm_vanilla", "cadm_pets", "vanilla_dm", "stacked_dm", "oracle_dm", "grbal",
                                    "rebal"])
@pytest.mark.parametrize("task_name", ["pendulum", "cartpole"])
def test_planning_and_fitting_create_every_tensor_on_the_models_device(method, task_name):
    spec = get_method(method)
    cfg = resolve_config({"task": task_name, "method": method, "preset": "tiny"})
    task = get_task(task_name)
    parts = spec.build(spec, task, cfg)
    env = make_env(task, "train", num_envs=2, seed=0, history_length=cfg["model"]["history_length"])
    env = append_transforms(env, parts.env_transforms)
    set_episode_length(env, 12)
    data, _ = collect(env, None, 2, seed=0, exclude_keys=parts.exclude_keys)
    td = env.reset()
    mode = DefaultDeviceCalls()
    with mode:
        parts.policy(td)
        fit_model(parts.loss, data, epochs=1, batch_size=4, segment_length=cfg["model"]["future_length"],
                  valid_fraction=0.0)
    assert not mode.calls, dict(mode.calls)


def test_the_check_sees_a_tensor_made_without_a_device():
    from torchrl_cadm.planners import rollout

    mode = DefaultDeviceCalls()
    with mode:
        rollout.__dict__["torch"].zeros(3)  # called from this test file, not the package: not counted
    assert not mode.calls
    code = compile("import torch\ndef make():\n    return torch.zeros(3)\n", "/x/torchrl_cadm/planners/fake.py", "exec")
    namespace: dict = {}
    exec(code, namespace)
    with mode:
        namespace["make"]()
    assert list(mode.calls) == ["planners/fake.py:3 zeros"]
