"""The RoboSuite probing scene stepped in one env (``ProbeSceneEnv``, ``env.batched=true``) and its
interventions: what the probing table's mist and separability rounds roll out from on RoboSuite."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mist_torchrl import exploration, keys
from mist_torchrl.envs import make_env

pytestmark = pytest.mark.robosuite


def _scene(num_envs, batched=True, seed=0):
    pytest.importorskip("robosuite")
    return make_env("robosuite", task="probe", num_envs=num_envs, seed=seed, batched=batched,
                    suite_kwargs={"horizon": 12})


def _cube(factors, names, i, what):
    return factors[..., names.index(f"cube{i}_{what}")]


def test_batched_scene_gives_the_serial_values():
    """Same seeds, same actions: the batched env's observations, factors and rewards equal ``SerialEnv``'s."""
    serial, batched = _scene(2, batched=False), _scene(2, batched=True)
    check_env_specs(batched)
    assert serial.suite_info == batched.suite_info
    outs = []
    for env in (serial, batched):
        env.set_seed(5)
        torch.manual_seed(0)
        outs.append(env.rollout(15, break_when_any_done=False))  # across the 12-step episode's end
    for key in (keys.OBSERVATION, keys.STATE_FACTORS, keys.REWARD, "done"):
        assert torch.allclose(outs[0]["next", key].float(), outs[1]["next", key].float(), atol=1e-5), key
    serial.close(), batched.close()


def test_interventions_set_the_variant_and_pairs_share_it():
    from mist_torchrl.envs.robosuite import PROBE_VARIANTS, variant_indices

    env = _scene(4)
    names = env.suite_info.factor_names
    hidden = [n for n in names if n.endswith(("_mass", "_friction"))]
    assert variant_indices(hidden) == [i for i, (k, _) in enumerate(PROBE_VARIANTS) if k in ("mass", "friction")]
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        reset = exploration.paired_reset(env, hidden, generator)
        variant = reset[keys.INTERVENTION, "probe_variant"]
        kept = reset[keys.INTERVENTION, "kept_cube"]
        assert torch.equal(variant[:2], variant[2:]) and torch.equal(kept[:2], kept[2:])
        assert variant[0] != variant[1]  # distinct values across pairs
        assert all(PROBE_VARIANTS[int(v)][0] in ("mass", "friction") for v in variant)
        start = exploration.rollout_policy(env, None, 3, reset)
        f = start[keys.STATE_FACTORS][:, 0]  # the reset's factors
        base_mass = _cube(f, names, int(kept[0]), "mass")[0]
        base_friction = _cube(f, names, int(kept[0]), "friction")[0]
        for row in range(4):
            kind, value = PROBE_VARIANTS[int(variant[row])]
            for i in range(3):
                mass, friction = _cube(f, names, i, "mass")[row], _cube(f, names, i, "friction")[row]
                scale = 1.0 if i == int(kept[row]) else value
                if kind == "mass":
                    assert math.isclose(mass, base_mass * scale, rel_tol=1e-4)
                else:
                    assert math.isclose(friction, base_friction * scale, rel_tol=1e-4)
    # Rows outside the mask draw as usual; the next reset without an intervention draws again too.
    masked = exploration.paired_reset(env, hidden, generator)
    masked[keys.INTERVENTION, "mask"] = torch.tensor([True, False, True, False])
    env.reset(intervention=masked[keys.INTERVENTION])
    sims = [a.env.env for a in env.base_env._adapters]
    forced = masked[keys.INTERVENTION, "probe_variant"]
    assert sims[0].episode_variant == forced[0] and sims[2].episode_variant == forced[2]
    drawn = set()
    for _ in range(6):
        env.reset()
        drawn.update(s.episode_variant for s in sims)
    assert len(drawn) > 2
    with pytest.raises(ValueError, match="no probe variant changes"):
        variant_indices(["eef_x"])
    env.close()


def test_scene_resets_after_close():
    """A collector's shutdown closes its env; the probing recipe collects from the same env again after it."""
    env = _scene(2)
    first = env.rollout(3)
    env.close()
    again = env.rollout(3)
    assert again.shape == first.shape and torch.isfinite(again["next", keys.OBSERVATION]).all()
