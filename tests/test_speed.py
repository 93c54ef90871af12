"""Tests of speed.py and of what makes the scripts' SAC update cheap (issue #7), on the scripts' own code.

    pytest tests/test_speed.py

Each restructuring of the update is held, in sac_single.py's own classes or its own `main`, to exact or float-tolerance
equality with the computation it replaced: frozen critics in the actor step, the unchecked Normal, fused Adam; and the
batched critics speed.py measures to the two critics'. test_every_script_runs_the_lean_update checks, in every script's
`main`, that the update uses them (and one actor pass per actor step: the temperature loss takes the actor step's
log-probs, whose formula tests/test_losses.py pins).
"""

import importlib
import tempfile

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import clas_sac
import envs
import results_io
import sac_single
import speed

OBS, ACT = 49, 14  # dual-arm-lift's sizes


def stand_in():
    """dual-arm-lift's spaces, without the simulator."""
    return speed.StandIn(OBS, ACT)


class ScalarReads(TorchDispatchMode):
    """Counts reads of a tensor's value back to the host (`.item()`, `bool(t)`): a sync on a GPU."""

    def __init__(self):
        super().__init__()
        self.count, self.armed = 0, True

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default and self.armed:
            self.count += 1
        return func(*args, **(kwargs or {}))


def actor_step_gradients(freeze):
    """Gradients of sac_single's policy loss through its critics (trainable, or frozen as its main's actor step)."""
    torch.manual_seed(0)
    actor, qf1, qf2 = (
        sac_single.Actor(stand_in(), 64),
        sac_single.SoftQNetwork(stand_in(), 64),
        sac_single.SoftQNetwork(stand_in(), 64),
    )
    obs = torch.randn(32, OBS)
    qf1.requires_grad_(not freeze)
    qf2.requires_grad_(not freeze)
    pi, log_pi, _ = actor.get_action(obs)
    sac_single.policy_loss(log_pi, qf1(obs, pi), qf2(obs, pi), torch.tensor(0.2)).backward()
    return [p.grad for p in actor.parameters()], [p.grad for p in list(qf1.parameters()) + list(qf2.parameters())]


def test_frozen_critics_give_the_actor_the_same_gradients_and_compute_no_critic_weight_gradient():
    actor_plain, critics_plain = actor_step_gradients(freeze=False)
    actor_frozen, critics_frozen = actor_step_gradients(freeze=True)
    assert all(torch.equal(a, b) for a, b in zip(actor_plain, actor_frozen))  # bit for bit
    assert all(g is None for g in critics_frozen)
    # trainable critics would add weight gradients, thrown away by the critic step's next zero_grad
    assert all(g is not None for g in critics_plain)


def test_unchecked_normal_draws_and_scores_exactly_as_the_checked_one_and_reads_nothing_back(monkeypatch):
    actor = sac_single.Actor(stand_in(), 64)
    obs = torch.randn(32, OBS)
    results, reads = {}, {}
    for checked in (False, True):
        if checked:  # sac_single's get_action with torch's default argument checks, as CleanRL's
            normal = torch.distributions.Normal
            monkeypatch.setattr(torch.distributions, "Normal", lambda loc, scale, validate_args: normal(loc, scale, True))
        torch.manual_seed(3)
        with ScalarReads() as counter:
            results[checked] = actor.get_action(obs)
        reads[checked] = counter.count
    assert all(torch.equal(a, b) for a, b in zip(results[False], results[True]))
    assert reads[False] == 0 and reads[True] > 0, reads  # the checks' `if not valid.all()`: a sync on a GPU


def test_fused_adam_trains_sac_single_as_the_for_loop_adam_to_float_tolerance(tmp_path, monkeypatch):
    args = dict(
        speed.PER_STEP,
        env=speed.stand_in_id(OBS, ACT),
        total_timesteps=66,
        learning_starts=60,  # six updates, three of them with actor steps
        batch_size=16,
        hidden_dim=32,
        buffer_size=1000,
        eval_frequency=0,
        save_model=True,
    )
    adam, weights = sac_single.optim.Adam, {}
    for fused in (True, False):
        monkeypatch.setattr(sac_single.optim, "Adam", lambda params, **kwargs: adam(params, **(kwargs | {"fused": fused})))
        run_dir = sac_single.main(sac_single.Args(**args, runs_dir=str(tmp_path / str(fused))))
        weights[fused] = sac_single.load_checkpoint(f"{run_dir}/checkpoints/step_66.pt")
    for part in ("actor", "qf1", "qf2", "qf1_target", "qf2_target"):
        for name, value in weights[True][part].items():
            torch.testing.assert_close(value, weights[False][part][name], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(weights[True]["log_alpha"], weights[False]["log_alpha"], rtol=1e-4, atol=1e-6)
    assert not all(  # the updates moved the weights: there was something to compare
        torch.equal(value, weights[True]["qf1_target"][name]) for name, value in weights[True]["qf1"].items()
    )


def test_the_temperature_loss_takes_the_actor_steps_own_log_probs(tmp_path, monkeypatch):
    # not exact against CleanRL by design (it redraws them from the updated actor): sac_single's main hands the
    # temperature loss the log-probs its policy loss used, those of the actor before its step; the loss detaches
    # them (its formula: tests/test_losses.py)
    policy_log_pis, temperature_log_pis = [], []
    policy_loss, temperature_loss = sac_single.policy_loss, sac_single.temperature_loss

    def recorded_policy_loss(log_pi, *rest):
        policy_log_pis.append(log_pi)
        return policy_loss(log_pi, *rest)

    def recorded_temperature_loss(log_alpha, log_pi, target_entropy):
        temperature_log_pis.append(log_pi)
        return temperature_loss(log_alpha, log_pi, target_entropy)

    monkeypatch.setattr(sac_single, "policy_loss", recorded_policy_loss)
    monkeypatch.setattr(sac_single, "temperature_loss", recorded_temperature_loss)
    args = dict(env=speed.stand_in_id(OBS, ACT), total_timesteps=66, learning_starts=60, batch_size=16, hidden_dim=32)
    sac_single.main(sac_single.Args(**speed.PER_STEP | args, buffer_size=1000, eval_frequency=0, runs_dir=str(tmp_path)))
    assert len(policy_log_pis) == 3 * 2  # updates 62, 64, 66: two actor steps each
    assert all(a is b for a, b in zip(policy_log_pis, temperature_log_pis, strict=True))


@pytest.mark.parametrize("batched", [speed.VmapCritics, speed.StackedCritics])
def test_batched_critics_give_the_two_critics_q_values_and_gradients(batched):
    torch.manual_seed(0)
    qf1, qf2 = sac_single.SoftQNetwork(stand_in(), 64), sac_single.SoftQNetwork(stand_in(), 64)
    both = batched(qf1, qf2)
    obs, actions, target = torch.randn(64, OBS), torch.rand(64, ACT) * 2 - 1, torch.randn(64)
    separate = torch.stack([qf1(obs, actions), qf2(obs, actions)])
    q = both(obs, actions)
    torch.testing.assert_close(q, separate)
    speed.critic_loss(separate, target).backward()
    speed.critic_loss(q, target).backward()
    if batched is speed.VmapCritics:
        grads = {name: p.grad for name, p in both.params.items()}
        for name, p in qf1.named_parameters():
            torch.testing.assert_close(grads[name][0], p.grad)
            torch.testing.assert_close(grads[name][1], dict(qf2.named_parameters())[name].grad)
    else:
        for i, layer in enumerate(("fc1", "fc2", "fc3")):
            for k, qf in enumerate((qf1, qf2)):
                torch.testing.assert_close(both.weights[i].grad[k], getattr(qf, layer).weight.grad.t())
                torch.testing.assert_close(both.biases[i].grad[k, 0], getattr(qf, layer).bias.grad)


def test_round_times_are_the_stand_ins_step_intervals_each_holding_its_rounds_updates(tmp_path, monkeypatch):
    # sac_single's main calls polyak_update twice per update (--target-network-frequency 1): when, in the
    # stand-in's steps, does each update run?
    steps_at_update, polyak = [], sac_single.polyak_update

    def recorded(online, target, tau):
        steps_at_update.append(len(speed.StandIn.last.times))
        polyak(online, target, tau)

    monkeypatch.setattr(sac_single, "polyak_update", recorded)
    monkeypatch.setattr(speed, "UPDATE_LEARNING_STARTS", 20)
    args = speed.defaults(speed.Args())
    timed, warmup = speed.round_times(speed.stand_in_id(OBS, ACT), args, str(tmp_path), 3, warmup=2, hidden_dim=32)
    # updates after steps 21..31; warm-up rounds: updates 21-24; timed rounds: 25-26, 27-28, 29-30 (from step 25 to
    # step 31); the update after the last step is not timed
    assert steps_at_update[::2] == list(range(21, 32)) and steps_at_update[1::2] == steps_at_update[::2]
    times = speed.StandIn.last.times
    assert len(times) == 31 and timed == [times[26] - times[24], times[28] - times[26], times[30] - times[28]]
    assert warmup == times[24] - times[20] > 0 and all(t > 0 for t in timed)
    steps_at_update.clear()
    speed.round_times(speed.stand_in_id(OBS, ACT), args, str(tmp_path), 3, warmup=2, hidden_dim=32, train_frequency=10**9)
    assert steps_at_update == []  # the update table's baseline: the loop and acting, no update


def test_compiled_networks_compiles_the_networks_the_script_builds_while_the_block_runs():
    actor_class, critic_class = sac_single.Actor, sac_single.SoftQNetwork
    with speed.compiled_networks(sac_single):
        actor, critic = sac_single.Actor(stand_in(), 32), sac_single.SoftQNetwork(stand_in(), 32)
    assert isinstance(actor, actor_class) and isinstance(critic, critic_class)
    assert actor._compiled_call_impl is not None and critic._compiled_call_impl is not None  # compiled at the first call
    assert (sac_single.Actor, sac_single.SoftQNetwork) == (actor_class, critic_class)
    assert sac_single.Actor(stand_in(), 32)._compiled_call_impl is None


def test_update_table_times_sac_singles_main_with_and_without_its_update(monkeypatch):
    monkeypatch.setattr(speed, "UPDATE_TASK", "cooperative-bar")  # the toy task's spaces (obs 8, action 4): no simulator
    monkeypatch.setattr(speed, "UPDATE_BLOCKS", 2)
    monkeypatch.setattr(speed, "UPDATE_WARMUP", 1)
    monkeypatch.setattr(speed, "UPDATE_LEARNING_STARTS", 256)
    table = speed.update_table(speed.defaults(speed.Args(tables=("update",), updates=2, compile=False, profile_rows=3)))
    lines = table.splitlines()
    header = lines.index(next(line for line in lines if line.startswith("| sac_single.py's main, on the stand-in |")))
    acting, scripts = ([cell.strip() for cell in line.strip("|").split("|")] for line in lines[header + 2 : header + 4])
    assert acting[0].startswith("the loop and acting, no update") and acting[3:] == ["", ""]
    assert scripts[0] == "the loop, acting and the update (the scripts)" and scripts[4] == "1.00x"
    assert 0 < float(scripts[3]) < float(scripts[1]) and float(acting[1]) < float(scripts[1])
    assert abs(float(scripts[2]) - 2 * float(scripts[1])) < 0.02
    assert "| two SoftQNetworks (the scripts) |" in table and "| total (under the profiler) |" in table
    # counted in the script's main, at the toy task's sizes: within the bounds of test_flop_count_of_an_update_step...
    mflop = float(table.split("FLOP bound: a step with its update does ")[1].split(" MFLOP")[0])
    lower = update_flop_lower_bound(obs=8, act=4) / 1e6
    assert lower < mflop < 4 * lower


@pytest.mark.parametrize("algorithm", results_io.ALGORITHMS)
def test_every_script_runs_the_lean_update(tmp_path, algorithm, monkeypatch):
    """Six update steps (61..66, no logging step among them) of a tiny run, instrumented: frozen
    critics in the actor loss only, one actor pass per actor step, fused Adam, and no value read
    back from the device once the updates run."""
    module = importlib.import_module(algorithm)
    starts = "warmup_steps" if "warmup_steps" in module.Args.__dataclass_fields__ else "learning_starts"
    extra = {"model_hidden_dim": 32} if "model_hidden_dim" in module.Args.__dataclass_fields__ else {}
    args = module.Args(
        **speed.PER_STEP
        | dict(
            env="dual-arm-lift",
            seed=1,
            total_timesteps=66,
            batch_size=16,
            hidden_dim=32,
            buffer_size=1000,
            max_episode_steps=30,
            eval_frequency=0,
            runs_dir=str(tmp_path / "runs"),
            **{starts: 60},
            **extra,
        )
    )
    reads, critic_calls, actor_passes, fused = ScalarReads(), [], [0], []

    forward = module.SoftQNetwork.forward

    def watched_forward(self, x, a):
        if torch.is_grad_enabled():
            trainable = [p.requires_grad for p in self.parameters()]
            critic_calls.append((a.requires_grad, all(trainable), any(trainable)))
            reads.armed = True  # from the first critic loss on, every read is in the update's hot path
        return forward(self, x, a)

    policy_class = getattr(module, "Policy", module.Actor)
    get_action = policy_class.get_action

    def counted_get_action(self, x, *rest, **kwargs):
        actor_passes[0] += x.shape[0] == args.batch_size  # the update's passes, not acting's batch of 1
        return get_action(self, x, *rest, **kwargs)

    adam = module.optim.Adam

    def recorded_adam(params, *rest, **kwargs):
        fused.append(kwargs.get("fused"))
        return adam(params, *rest, **kwargs)

    monkeypatch.setattr(module.SoftQNetwork, "forward", watched_forward)
    monkeypatch.setattr(policy_class, "get_action", counted_get_action)
    monkeypatch.setattr(module.optim, "Adam", recorded_adam)
    reads.armed = False
    with reads:
        module.main(args)

    assert fused and all(fused), fused
    assert reads.count == 0, f"{reads.count} reads from the device in the update steps"
    actor_loss_calls = [c for c in critic_calls if c[0]]
    critic_loss_calls = [c for c in critic_calls if not c[0]]
    assert actor_loss_calls and not any(any_trainable for _, _, any_trainable in actor_loss_calls)
    assert critic_loss_calls and all(all_trainable for _, all_trainable, _ in critic_loss_calls)
    # 6 update steps: 6 target passes, and at the 3 policy steps 2 actor steps of one pass each
    assert actor_passes[0] == 6 + 3 * 2


def test_the_algorithm_list_is_the_scripts_that_define_one_and_an_unknown_name_is_refused():
    assert sorted(speed.ALGORITHMS) == ["clas_sac", "laser_sac", "sac_fulldec", "sac_sharedq", "sac_single"]
    with pytest.raises(SystemExit, match=r"unknown --algorithms value 'sac'; valid: clas_sac, laser_sac, "):
        speed.defaults(speed.Args(algorithms=("sac_single", "sac")))
    with pytest.raises(SystemExit, match=r"unknown --train-task 'Pendulum-v1'; valid: dual-arm-peg-in-hole, "):
        speed.defaults(speed.Args(train_task="Pendulum-v1"))


def test_steps_per_second_is_the_median_blocks_rate_with_the_resets_untimed(monkeypatch):
    clock, costs = [0.0], iter([1.0, 3.0, 2.0])  # seconds per step in each block
    cost = [0.0]

    def reset():
        clock[0] += 100.0  # never timed
        cost[0] = next(costs)

    def step():
        clock[0] += cost[0]

    monkeypatch.setattr(speed.time, "perf_counter", lambda: clock[0])
    assert speed.steps_per_second(step, reset, steps=4, blocks=3) == 0.5  # rates 1, 1/3, 1/2 steps/s


@pytest.mark.parametrize("observability", ["partial", "full"])
def test_clas_latent_layout_keeps_its_index_tensors_on_the_device(observability):
    # a host index into a device tensor is copied to the device at every call: a sync on a GPU
    agents = (envs.Agent("A", slice(0, 5), slice(0, 3)), envs.Agent("B", slice(5, 10), slice(3, 5)))
    layout = envs.Layout(agents, slice(10, 14))
    latent = clas_sac.LatentLayout(layout, observability, device="meta")
    indices = latent.policy_obs + latent.decoder_obs + latent.decoder_latent + [latent.shared_latent]
    assert all(index.device.type == "meta" for index in indices)


def test_train_table_times_each_script_at_one_and_two_envs_and_the_benchmark_schedule():
    args = speed.defaults(
        speed.Args(tables=("train",), algorithms=("sac_single",), num_envs=(1, 2), train_steps=100, learning_starts=100)
    )
    table = speed.train_table(args)
    header, _, row = table.splitlines()[-3:]
    assert header.startswith(
        "| script | steps/s, 1 env | steps/s, 2 envs | 2 vs 1 | steps/s, benchmark schedule | benchmark vs 1 env |"
    )
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[0] == "`sac_single.py`"
    assert float(cells[1]) > 0 and float(cells[2]) > 0 and float(cells[4]) > 0
    # the ratios are of the unrounded rates: within what rounding the rates to 0.1 (and the ratio to 0.01) allows
    for ratio, a, b in ((cells[3], cells[2], cells[1]), (cells[5], cells[4], cells[1])):
        a, b = float(a), float(b)
        assert ratio.endswith("x") and abs(float(ratio[:-1]) - a / b) <= 1.1 * (a / b) * (0.05 / a + 0.05 / b) + 0.005
    assert 0 < float(cells[7]) < float(cells[6])  # the update: part of the step
    # sac_single at dual-arm-lift's sizes, batch 256: 0.66 GFLOP per update step (counted in issue #11)
    assert 0.5 < float(cells[8]) < 0.8 and float(cells[9]) > 0


def update_flop_lower_bound(obs, act, hidden=256, batch=256):
    """sac_single.py's update (256x256, batch 256): critic step (forward both critics on the batch and on next states,
    backward), actor step (forward + backward through both critics). Forward: actor twice (next state, actor step),
    target critics twice, critics 2 + 2; the backward passes (about 2x forward of what is trained) come on top."""
    mlp = lambda n_in, n_out: 2 * (n_in * hidden + hidden * hidden + hidden * n_out)  # noqa: E731  FLOP per sample, forward
    critic, actor = mlp(obs + act, 1), mlp(obs, 2 * act)
    return batch * (2 * actor + 6 * critic)


def test_flop_count_of_an_update_step_grows_with_the_batch():
    args = speed.defaults(speed.Args())
    with tempfile.TemporaryDirectory() as runs_dir:
        one = speed.flops_per_update_step("sac_single", args, runs_dir, starts=100, steps=20)
    # at dual-arm-lift's sizes: counted, not modelled
    lower = update_flop_lower_bound(obs=49, act=14)
    assert lower < one < 4 * lower
