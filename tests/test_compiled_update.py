"""The compiled losses compute the eager step's update, compile once, fall back with a warning, and save/load."""

import warnings

import numpy as np
import pytest
import torch as th
import torch._dynamo
from conftest import RecordingLogger, make_fixed_batch

import sb3_meso.common.compilation as compilation_module
from sb3_meso import MeSO

# Small networks: compilation takes a few seconds per model on 2 cores, the comparison does not need 256 units.
SMALL = dict(net_arch=[32, 32])


@pytest.fixture(autouse=True)
def fresh_dynamo():
    """Each test compiles from scratch, so one test's cache entries cannot stand in for another's."""
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def train_pair(monkeypatch, n_step=False, gradient_steps=3, **kwargs):
    """Two models with the same initial weights, compiled and eager; the same seeded draws and minibatch."""
    batch = make_fixed_batch(3, 1, 32)
    if n_step:
        # n-step replay: a per-sample discount gamma ** n
        batch = batch._replace(discounts=0.99 ** th.randint(1, 4, (32, 1), generator=th.Generator().manual_seed(5)))
    kwargs.setdefault("policy_kwargs", SMALL)
    models = {}
    for compiled in (True, False):
        model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=32, seed=0, compile_update=compiled, **kwargs)
        monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kw: batch)
        model._current_progress_remaining = 0.6
        model.set_logger(RecordingLogger())
        th.manual_seed(42)
        model.train(gradient_steps=gradient_steps, batch_size=32)
        models[compiled] = model
    return models[True], models[False]


def assert_same_update(compiled: MeSO, eager: MeSO) -> None:
    assert compiled.uses_compiled_update and not eager.uses_compiled_update
    for module in ("actor", "critic", "critic_target"):
        compiled_params = dict(getattr(compiled, module).named_parameters())
        for name, param in getattr(eager, module).named_parameters():
            assert th.allclose(compiled_params[name], param, rtol=1e-5, atol=1e-6), f"{module}.{name}"
            if module != "critic_target":
                # The gradients of the last step, not only the (Adam-normalised) parameters, relative to their scale
                error = (compiled_params[name].grad - param.grad).abs().max()
                assert error <= 1e-4 * param.grad.abs().max() + 1e-9, f"{module}.{name}.grad"
    if eager.log_ent_coef is not None:
        assert th.allclose(compiled.log_ent_coef, eager.log_ent_coef, rtol=1e-6)
    assert compiled.logger.history.keys() == eager.logger.history.keys()
    for key, values in eager.logger.history.items():
        assert compiled.logger.history[key] == pytest.approx(values, rel=1e-5, abs=1e-7), key
    # The models were updated: the comparison is not between two untouched copies.
    assert not th.equal(eager.critic.q_networks[0].weight, eager.critic_target.q_networks[0].weight)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(),
        dict(n_ratio_samples=4, ratio_clip=(0.95, 1.05), forward_kl_gradient="pathwise"),
        dict(beta=0.0, n_ratio_samples=1),
        dict(n_step=True, ent_coef=0.2, alpha_prime_schedule="constant", alpha_prime_weight=2.0),
    ],
)
def test_compiled_step_equals_eager_step(monkeypatch, kwargs):
    captured_before = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    compiled, eager = train_pair(monkeypatch, **kwargs)
    # The compiled losses ran (two graphs: critic and actor), and the comparison is not eager against eager.
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] - captured_before == 2
    assert_same_update(compiled, eager)


def test_compiles_once_per_process(monkeypatch):
    compiled, _ = train_pair(monkeypatch, gradient_steps=1)
    # Later calls with another progress (so another alpha'), learning rate and batch must not compile again.
    with torch._dynamo.config.patch(error_on_recompile=True):
        for progress in (0.5, 0.2):
            compiled._current_progress_remaining = progress
            compiled.lr_schedule = lambda _: 1e-3
            compiled.train(gradient_steps=2, batch_size=32)
    assert compiled.uses_compiled_update


def test_every_model_of_a_process_runs_compiled(monkeypatch):
    # Dynamo caches compiled graphs per code object, 8 at most: every model's losses once shared one code object,
    # and from the ninth model of a process on they ran eagerly while uses_compiled_update said compiled
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "1")
    frames = torch._dynamo.utils.counters["frames"]
    before = frames["total"], frames["ok"]
    for seed in range(torch._dynamo.config.recompile_limit + 2):
        model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=8, batch_size=8, policy_kwargs=dict(net_arch=[8]), seed=seed)
        model.learn(9)
        assert model.uses_compiled_update
    compiled_frames = frames["ok"] - before[1]
    # Each model compiled both of its losses, and dynamo gave none up
    assert (frames["total"] - before[0], compiled_frames) == (2 * (seed + 1), 2 * (seed + 1))


def failing_compile(loss, device):
    """A compiler that fails at the first call, as torch.compile does without a working C++ compiler."""

    def broken_backend(graph_module, example_inputs):
        raise RuntimeError("no C++ compiler found")

    return th.compile(loss, backend=broken_backend)


def test_compilation_failure_falls_back_to_eager_with_one_warning(monkeypatch):
    monkeypatch.setattr(compilation_module, "compile_loss", failing_compile)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fallen_back, eager = train_pair(monkeypatch)
    messages = [str(w.message) for w in caught if "compiled update failed" in str(w.message)]
    assert len(messages) == 1 and "no C++ compiler found" in messages[0] and "eager step runs instead" in messages[0]
    assert not fallen_back.uses_compiled_update
    # The failed step was redone eagerly with the same inputs: both models took the same three steps.
    for name, param in eager.policy.named_parameters():
        assert th.allclose(dict(fallen_back.policy.named_parameters())[name], param, rtol=1e-6, atol=1e-7), name


def test_an_error_of_the_loss_itself_is_raised(monkeypatch):
    """A genuine error (here a NaN policy's) is raised by the eager step too, not hidden by the fallback."""
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=16, compile_update=True, policy_kwargs=SMALL)
    model.learn(20)

    def nan_check_loss(*args):
        raise ValueError("Expected parameter loc to satisfy the constraint Real()")

    monkeypatch.setattr(model, "_actor_loss", nan_check_loss)
    monkeypatch.setattr(model, "_compiled_actor_loss", nan_check_loss)
    with pytest.warns(UserWarning, match="compiled update failed"), pytest.raises(ValueError, match="loc"):
        model.train(gradient_steps=1, batch_size=16)


def test_default_compiles_unless_the_environment_says_not(monkeypatch):
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "1")
    assert MeSO("MlpPolicy", "Pendulum-v1").uses_compiled_update
    assert not MeSO("MlpPolicy", "Pendulum-v1", compile_update=False).uses_compiled_update
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "0")
    assert not MeSO("MlpPolicy", "Pendulum-v1").uses_compiled_update
    assert MeSO("MlpPolicy", "Pendulum-v1", compile_update=True).uses_compiled_update


def test_save_load_with_compiled_update(tmp_path):
    model = MeSO(
        "MlpPolicy", "Pendulum-v1", learning_starts=20, batch_size=16, compile_update=True, policy_kwargs=SMALL, seed=1
    )
    model.learn(60)
    model.save(tmp_path / "model")
    loaded = MeSO.load(tmp_path / "model", env=model.get_env())
    assert loaded.uses_compiled_update and loaded.compile_update is True
    obs = np.zeros((1, 3), dtype=np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.uses_compiled_update
    assert all(th.isfinite(p).all() for p in loaded.policy.parameters())


@pytest.mark.skipif(not th.ops.mkldnn._is_mkldnn_bf16_supported(), reason="this CPU has no bf16 matrix instructions")
def test_bf16_matmul_changes_only_the_products_precision(monkeypatch):
    models = {}
    for bf16 in (True, False):
        batch = make_fixed_batch(3, 1, 32)
        model = MeSO(
            "MlpPolicy", "Pendulum-v1", learning_starts=10, batch_size=32, seed=0, bf16_matmul=bf16, policy_kwargs=SMALL
        )
        monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, batch=batch, **kw: batch)
        model.set_logger(RecordingLogger())
        th.manual_seed(42)
        model.train(gradient_steps=1, batch_size=32)
        models[bf16] = model
    # The global matmul setting is restored after the step
    assert th.backends.mkldnn.matmul.fp32_precision == "none"
    bf16_losses, fp32_losses = (models[flag].logger.history for flag in (True, False))
    # bf16 products: relative error of the order of bf16's 2^-8, not equal, not far
    for key in ("critic_loss", "actor_loss", "q_mean"):
        assert bf16_losses[key][0] != fp32_losses[key][0], key
        assert bf16_losses[key][0] == pytest.approx(fp32_losses[key][0], rel=0.05, abs=1e-3), key
    for param in models[True].policy.parameters():
        assert param.dtype == th.float32


def test_uses_bf16_matmul_says_what_runs():
    assert not MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL).uses_bf16_matmul
    if th.ops.mkldnn._is_mkldnn_bf16_supported():
        assert MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL, bf16_matmul=True).uses_bf16_matmul
    else:
        with pytest.raises(ValueError, match="no bf16 matrix instructions"):
            MeSO("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL, bf16_matmul=True)


def test_bf16_matmul_bad_value():
    with pytest.raises(ValueError, match="`bf16_matmul` must be a bool"):
        MeSO("MlpPolicy", "Pendulum-v1", bf16_matmul="yes")
