"""Task-instruction encoders: the offline MiniLM package, the cache, the descriptor transform."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mist_torchrl import keys
from mist_torchrl.text import CachedTextEncoder, MiniLMEncoder, TaskDescriptor, make_text_encoder

pytestmark = pytest.mark.text


@pytest.fixture(scope="module")
def minilm():
    return MiniLMEncoder()


def test_minilm_loads_offline_and_separates_meanings(minilm):
    e = minilm.encode(["open the drawer", "pull the drawer open", "make the cheetah run forward"])
    assert e.shape == (3, 384) and torch.allclose(e.norm(dim=-1), torch.ones(3), atol=1e-4)
    assert e[0] @ e[1] > e[0] @ e[2] + 0.2


def test_cache_memory_and_disk(minilm, tmp_path):
    cached = CachedTextEncoder(minilm, cache_dir=tmp_path)
    a = cached.encode(["open the door", "open the door", "close the drawer"])
    assert cached.misses == 2 and torch.equal(a[0], a[1])
    cached.encode(["open the door"])
    assert cached.misses == 2 and len(list(tmp_path.glob("*.pt"))) == 2
    again = CachedTextEncoder(minilm, cache_dir=tmp_path)  # a new process would read the files
    b = again.encode(["close the drawer"])
    assert again.misses == 0 and torch.equal(b[0], a[2])


def test_unknown_and_missing_encoders():
    with pytest.raises(ValueError, match="valid: minilm, roberta, transformers"):
        make_text_encoder("word2vec")
    with pytest.raises(OSError, match="not available locally"):
        make_text_encoder("transformers", model="no-such/encoder-anywhere")


def test_task_descriptor_transform(minilm):
    from mist_torchrl.envs import make_env

    env = make_env("factored", task="default", num_envs=2)
    g = minilm.encode(["reach the goal"])[0]
    env.append_transform(TaskDescriptor(g))
    check_env_specs(env)
    td = env.rollout(3)
    assert torch.equal(td[keys.TASK][1, 2], g) and torch.equal(td["next", keys.TASK][0, 0], g)
