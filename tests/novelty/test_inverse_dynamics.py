"""E3B's inverse-dynamics embedding and its LossModule."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, OneHot, Unbounded

from torchrl_adventurer.novelty import InverseDynamicsEmbedding, InverseDynamicsLoss
from torchrl_adventurer.trainers.ppo import minibatch_update

MOVES = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def _transitions(n, *, noise_dims=0, seed=0, one_hot=False):
    """A point on a plane moved by one of four actions; ``noise_dims`` features drawn afresh every step."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(n, 2, generator=g)
    action = torch.randint(4, (n,), generator=g)
    obs = torch.cat([pos, torch.randn(n, noise_dims, generator=g)], -1)
    nxt = torch.cat([pos + MOVES[action], torch.randn(n, noise_dims, generator=g)], -1)
    act = torch.nn.functional.one_hot(action, 4) if one_hot else action
    return TensorDict({"observation": obs, "action": act, "next": {"observation": nxt}}, [n])


def _fit(phi, data, steps=150):
    loss = InverseDynamicsLoss(phi)
    optim = torch.optim.Adam(phi.parameters(), lr=3e-3)
    phi.update_normalizer(data["observation"])
    for _ in range(steps // 4):
        logs = minibatch_update(
            loss, optim, data, epochs=1, minibatches=4, max_grad_norm=10.0, logs=("loss_inverse_dynamics", "accuracy")
        )
    return logs


@pytest.mark.parametrize("one_hot", [False, True])
def test_the_embedding_learns_which_action_moved_the_point(one_hot):
    torch.manual_seed(0)
    spec = OneHot(4) if one_hot else Categorical(4)
    phi = InverseDynamicsEmbedding((2,), spec, latent_dim=16, hidden=64)
    data, held_out = _transitions(1024, one_hot=one_hot), _transitions(256, seed=1, one_hot=one_hot)
    before = float(phi.loss(held_out["observation"], held_out["action"], held_out["next", "observation"])["accuracy"])
    _fit(phi, data, steps=400)
    after = phi.loss(held_out["observation"], held_out["action"], held_out["next", "observation"])
    assert before < 0.5 and float(after["accuracy"]) > 0.95  # chance is 0.25


def test_continuous_actions_regress_the_move():
    torch.manual_seed(0)
    phi = InverseDynamicsEmbedding((2,), Bounded(-1.0, 1.0, shape=(2,)), latent_dim=16, hidden=64)
    data = _transitions(1024)
    data["action"] = MOVES[data["action"]]
    first = phi.loss(data["observation"], data["action"], data["next", "observation"])["loss_inverse_dynamics"].item()
    _fit(phi, data, steps=400)
    last = phi.loss(data["observation"], data["action"], data["next", "observation"])["loss_inverse_dynamics"].item()
    assert last < 0.1 * first and "accuracy" not in phi.loss(data["observation"], data["action"], data["observation"])


def test_trained_the_embedding_cares_less_for_what_the_actions_do_not_move():
    """E3B's point: features no action controls (drawn afresh each step) matter less to phi than those that
    the actions move, once trained. Measured as the change of phi per unit change of each kind of feature."""
    torch.manual_seed(0)
    phi = InverseDynamicsEmbedding((6,), Categorical(4), latent_dim=16, hidden=64)
    data = _transitions(2048, noise_dims=4)

    def sensitivity():
        x = data["observation"][:256]
        with torch.no_grad():
            base = phi(x)
            out = []
            for dims in (slice(0, 2), slice(2, 6)):
                y = x.clone()
                y[:, dims] += 0.5
                out.append(float((phi(y) - base).norm(dim=-1).mean()))
        return out[1] / out[0]  # noise over controlled

    before = sensitivity()
    _fit(phi, data, steps=600)
    assert sensitivity() < 0.5 * before


def test_frames_are_scaled_and_wrong_shapes_named():
    phi = InverseDynamicsEmbedding((3, 28, 28), Categorical(7), latent_dim=8, hidden=16, channels=(8, 8, 8))
    frames = torch.randint(0, 256, (5, 3, 28, 28), dtype=torch.uint8)
    assert torch.allclose(phi(frames), phi(frames.float() / 255), atol=1e-6)
    with pytest.raises(ValueError, match="channels-last"):
        phi(torch.zeros(5, 28, 28, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="expects 5 action indices"):
        phi.loss(frames, torch.zeros(5, 2, dtype=torch.long), frames)
    with pytest.raises(ValueError, match=r"action indices in \[0, 7\], outside the spec's 7 actions"):
        phi.loss(frames, torch.tensor([0, 1, 2, 3, 7]), frames)
    with pytest.raises(TypeError, match="Categorical / OneHot action spec"):
        InverseDynamicsEmbedding((4,), Unbounded(shape=(), dtype=torch.int64))


def test_the_loss_module_reads_its_keys_and_names_the_fix():
    phi = InverseDynamicsEmbedding((2,), Categorical(4), latent_dim=8, hidden=16)
    data = _transitions(32)
    loss = InverseDynamicsLoss(phi)
    assert loss.in_keys == ["observation", "action", ("next", "observation")]
    mean = loss(data)["loss_inverse_dynamics"]
    total = InverseDynamicsLoss(phi, reduction="sum")(data)["loss_inverse_dynamics"]
    assert torch.allclose(total, 32 * mean)
    moved = TensorDict({"obs": data["observation"], "act": data["action"], "obs2": data["next", "observation"]}, [32])
    loss.set_keys(observation="obs", action="act", next_observation="obs2")
    assert torch.allclose(loss(moved)["loss_inverse_dynamics"], mean)
    with pytest.raises(KeyError, match=r"loss.set_keys\(observation=..., action=..., next_observation=...\)"):
        loss(data)
    with pytest.raises(TypeError, match="needs an InverseDynamicsEmbedding"):
        InverseDynamicsLoss(torch.nn.Linear(2, 2))
