"""Two-stream GAE: extrinsic and intrinsic advantages with separate discounts.

``A = A_e + beta * A_i`` (Adventurer, Liu & Liu, arXiv 2503.18612, Sec. 4; the
two-critic design of RND, Burda et al. 2018).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.value import ValueEstimatorBase
from torchrl.objectives.value.functional import generalized_advantage_estimate

from .. import keys as K

__all__ = ["dual_gae", "DualGAE", "EPISODIC_INTRINSIC"]

#: what the intrinsic stream does at an episode end: carry on across it (RND's), stop like the extrinsic one, or stop
#: and bootstrap from the last state's value at every end
EPISODIC_INTRINSIC = (False, True, "bootstrap")


def _intrinsic_end(mode) -> bool | str:
    """``mode`` as one of :data:`EPISODIC_INTRINSIC` (a truthy or falsy value as a bool); anything else refused."""
    if mode not in EPISODIC_INTRINSIC:
        raise ValueError(f"episodic_intrinsic must be one of {EPISODIC_INTRINSIC}, got {mode!r}")
    return mode if mode == "bootstrap" else bool(mode)


def dual_gae(
    reward_ext: torch.Tensor,
    reward_int: torch.Tensor,
    value_ext: torch.Tensor,
    next_value_ext: torch.Tensor,
    value_int: torch.Tensor,
    next_value_int: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    *,
    gamma_ext: float = 0.999,
    gamma_int: float = 0.99,
    lmbda: float = 0.95,
    beta: float = 0.3,
    episodic_intrinsic: bool | str = False,
    time_dim: int = -2,
) -> dict[str, torch.Tensor]:
    """Pure two-stream GAE over tensors shaped ``[*batch, T, 1]`` (time at ``time_dim``).

    The extrinsic stream stops at episode ends (``done``) and bootstraps unless
    ``terminated`` (a truncated episode bootstraps from its last ``next`` value).
    The intrinsic stream is non-episodic by default, as in RND: it neither stops
    nor stops bootstrapping at episode ends, since novelty does not end with a
    game over. ``episodic_intrinsic=True`` treats it like the extrinsic stream.
    ``episodic_intrinsic="bootstrap"`` stops it at every episode end and
    bootstraps from the last ``next`` value there, as at a truncation: an end is
    then neither paid with the next episode's intrinsic return (which a restored
    start makes large) nor charged with the loss of all that would follow it.

    Returns ``advantage`` (= A_e + beta * A_i), ``advantage_ext``,
    ``advantage_int``, ``value_target_ext`` and ``value_target_int``.
    """
    episodic_intrinsic = _intrinsic_end(episodic_intrinsic)
    done, terminated = done.bool(), terminated.bool()
    adv_e, vt_e = generalized_advantage_estimate(
        gamma_ext, lmbda, value_ext, next_value_ext, reward_ext, done, terminated, time_dim=time_dim
    )
    if episodic_intrinsic == "bootstrap":  # every end a truncation: cut, valued by V_int of its last state
        done_i, term_i = done, torch.zeros_like(done)
    elif episodic_intrinsic:
        done_i, term_i = done, terminated
    else:
        done_i = term_i = torch.zeros_like(done)
    adv_i, vt_i = generalized_advantage_estimate(
        gamma_int, lmbda, value_int, next_value_int, reward_int, done_i, term_i, time_dim=time_dim
    )
    return {
        "advantage": adv_e + beta * adv_i,
        "advantage_ext": adv_e,
        "advantage_int": adv_i,
        "value_target_ext": vt_e,
        "value_target_int": vt_i,
    }


class DualGAE(ValueEstimatorBase):
    """Two-stream GAE as a TorchRL value estimator (:class:`~torchrl.objectives.value.ValueEstimatorBase`).

    ``A = A_e + beta * A_i`` (Adventurer, Liu & Liu, arXiv 2503.18612, Sec. 4;
    the two critics and two discounts of RND, Burda et al. 2018).

    Runs ``value_network`` (a module writing ``state_value_ext`` and
    ``state_value_int``) on the batch and on its ``"next"`` entries without
    gradients, then :func:`dual_gae` over the time dimension (the last batch
    dimension, as a TorchRL collector lays a batch out: ``[num_envs, T]``).

    Writes ``advantage`` (A_e + beta * A_i), ``advantage_ext``,
    ``advantage_int``, ``value_target_ext``, ``value_target_int`` and
    ``value_target``: the two targets concatenated on the last dim,
    ``[..., 2] = [ext, int]``. That is the contract with a dual value head:
    a critic whose ``state_value`` is ``[V_ext, V_int]`` (as
    :func:`~torchrl_adventurer.models.make_models` builds it) regresses both
    heads on it in ``ClipPPOLoss``'s critic loss (``tests/objectives/test_dual_gae.py``).

    Two ways to use it with ``ClipPPOLoss``, as with TorchRL's ``GAE``: call
    it on the collected ``[num_envs, T]`` batch before splitting it into
    minibatches (the loss then finds ``advantage`` and skips its own
    estimator; the recipe does this), or make it the loss's estimator with
    ``DualGAE.for_loss(loss, ...).attach(loss)`` (the loss's critic and keys),
    which the loss runs on any batch that has no ``advantage`` yet. Plain
    ``loss.value_estimator = DualGAE(...)`` does not work, for TorchRL's
    ``GAE`` either: ``nn.Module.__setattr__`` files a module value as a
    submodule and never reaches the loss's ``value_estimator`` setter, so
    the loss keeps its default GAE (torchrl 0.15). A minibatch has no time
    dimension, so give the estimator whole trajectories. A flat ``[N * T]`` batch whose ``("collector",
    "traj_ids")`` change without an episode end is refused (its steps from
    different envs would be chained into one trajectory).

    Keys are set with :meth:`set_keys` (TorchRL's convention; the keys it
    accepts are :class:`DualGAE._AcceptedKeys`). The hyper-parameters are
    buffers, so they follow ``.to()`` and ``state_dict()``.

    Args:
        value_network (torch.nn.Module | None): module writing the two value keys
            (``None``: the values must already be in the batch and under ``"next"``).

    Keyword Args:
        gamma_ext (float): extrinsic discount. Default: 0.999 (RND), or ``gamma`` when given.
        gamma_int (float): intrinsic discount. Default: 0.99 (RND).
        lmbda (float): GAE lambda. Default: 0.95.
        beta (float): weight of the intrinsic advantage; with
            ``ClipPPOLoss(normalize_advantage=True)`` only the ratio of the two
            streams matters. Default: 0.3 (the paper).
        episodic_intrinsic (bool or "bootstrap"): stop the intrinsic stream at episode
            ends (``True``: as the extrinsic one; ``"bootstrap"``: at every end
            bootstrapping from the last ``next`` value, as at a truncation).
            Default: False (it runs on across them, as in RND).
        shifted (bool): reuse V(state) of step t + 1 as V(next state) of step t
            while the episode goes on, running ``value_network`` on ``"next"``
            only at episode ends and the last step (about half the work; right
            for collector batches). Default: False.
        differentiable (bool): let gradients flow from the advantages and targets
            into the critic, as TorchRL's ``GAE(differentiable=True)``; else
            they are computed under ``torch.no_grad()``. Default: False.
        gamma (float | None): the discount a loss hands every estimator it builds
            (``dispatch_value_estimator``); taken as ``gamma_ext`` when that is
            not given. Default: None.
        device (torch.device | None): device of the hyper-parameter buffers.
            Default: None (torch's default device).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> T = 4
        >>> z = torch.zeros(2, T, 1)
        >>> td = TensorDict({"state_value_ext": z, "state_value_int": z,
        ...     "next": {"reward": torch.ones(2, T, 1), "intrinsic_reward": z,
        ...              "done": z.bool(), "terminated": z.bool(),
        ...              "state_value_ext": z, "state_value_int": z}}, [2, T])
        >>> DualGAE(None, gamma_ext=0.5, lmbda=1.0)(td)["advantage"][0, :, 0]
        tensor([1.8750, 1.7500, 1.5000, 1.0000])
    """

    @dataclass
    class _AcceptedKeys(ValueEstimatorBase._AcceptedKeys):
        """The keys DualGAE reads and writes, set with :meth:`DualGAE.set_keys`.

        Beside TorchRL's (``advantage``, ``value_target``, ``reward``,
        ``done``, ``terminated``, ...): ``intrinsic_reward`` (read under
        ``"next"``), ``value_ext`` / ``value_int`` (the two heads' values),
        and the per-stream outputs ``advantage_ext``, ``advantage_int``,
        ``value_target_ext``, ``value_target_int``.
        """

        intrinsic_reward: NestedKey = K.INTRINSIC_REWARD
        value_ext: NestedKey = K.STATE_VALUE_EXT
        value_int: NestedKey = K.STATE_VALUE_INT
        advantage_ext: NestedKey = K.ADVANTAGE_EXT
        advantage_int: NestedKey = K.ADVANTAGE_INT
        value_target_ext: NestedKey = K.VALUE_TARGET_EXT
        value_target_int: NestedKey = K.VALUE_TARGET_INT

    default_keys = _AcceptedKeys

    def __init__(
        self,
        value_network: torch.nn.Module | None = None,
        *,
        gamma_ext: float | None = None,
        gamma_int: float = 0.99,
        lmbda: float = 0.95,
        beta: float = 0.3,
        episodic_intrinsic: bool | str = False,
        shifted: bool = False,
        differentiable: bool = False,
        gamma: float | None = None,
        device: torch.device | None = None,
    ):
        gamma_ext = (0.999 if gamma is None else float(gamma)) if gamma_ext is None else gamma_ext
        for name, g in (("gamma_ext", gamma_ext), ("gamma_int", gamma_int), ("lmbda", lmbda)):
            if not 0.0 <= float(g) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {g}")
        if float(beta) < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        episodic_intrinsic = _intrinsic_end(episodic_intrinsic)  # refused here, before any batch
        super().__init__(value_network=value_network, device=device)
        self.shifted_values = bool(shifted)
        self.differentiable = bool(differentiable)
        self.episodic_intrinsic = episodic_intrinsic
        for name, v in (("gamma_ext", gamma_ext), ("gamma_int", gamma_int), ("lmbda", lmbda), ("beta", beta)):
            self.register_buffer(name, torch.tensor(float(v), device=self._device))

    @classmethod
    def for_loss(cls, loss_module, **hyperparams) -> DualGAE:
        """A DualGAE for ``loss_module`` (TorchRL's hook for building a
        loss's estimator): its critic as the value network, its
        ``advantage`` / ``value_target`` / ``reward`` / ``done`` /
        ``terminated`` keys; set it with ``loss_module.value_estimator = ...``."""
        est = super().for_loss(loss_module, **hyperparams)
        keys = loss_module.tensor_keys
        est.set_keys(
            **{
                k: getattr(keys, k)
                for k in ("advantage", "value_target", "reward", "done", "terminated")
                if hasattr(keys, k)
            }
        )
        return est

    def attach(self, loss_module) -> DualGAE:
        """Make this the value estimator of ``loss_module`` (through the loss's
        own ``value_estimator`` setter, which attribute assignment bypasses;
        see the class docstring). Returns ``self``."""
        prop = getattr(type(loss_module), "value_estimator", None)
        if not isinstance(prop, property) or prop.fset is None:
            raise TypeError(
                f"{type(loss_module).__name__} has no value_estimator setter: it is not a TorchRL LossModule"
            )
        prop.fset(loss_module, self)
        # the loss hands its value estimator the parameters of its own critic; with make_models' critics that is
        # another module over the same sub-modules as value_network, so they are swapped in through it
        self._params_owner = [getattr(loss_module, "critic_network", None)]
        return self

    def _weights(self, params: TensorDictBase | None):
        """``params`` swapped in for the ``with`` block: into ``value_network`` when they are its
        parameters, else into the critic of the loss this estimator is attached to (a module over the
        same sub-modules, as ``ClipPPOLoss`` passes); nothing when ``None``."""
        if params is None:
            return contextlib.nullcontext()
        keys = set(params.keys(True, True))
        for module in (self.value_network, *getattr(self, "_params_owner", [])):
            if module is not None and keys == set(TensorDict.from_module(module).keys(True, True)):
                return params.to_module(module)
        raise ValueError(
            "DualGAE got params that are neither its value network's nor those of the critic of the loss it is "
            "attached to (DualGAE.attach): pass TensorDict.from_module(value_network)-shaped params"
        )

    @property
    def in_keys(self):
        k = self.tensor_keys
        keys = [k.value_ext, k.value_int] + [
            ("next", key) for key in (k.reward, k.intrinsic_reward, k.done, k.terminated)
        ]
        if self.value_network is not None:
            keys += list(self.value_network.in_keys)
        return keys

    @property
    def out_keys(self):
        k = self.tensor_keys
        return [k.advantage, k.advantage_ext, k.advantage_int, k.value_target_ext, k.value_target_int, k.value_target]

    def _next_values_shifted(self, tensordict: TensorDictBase) -> None:
        k = self.tensor_keys
        nxt = tensordict.get("next")
        time_dim = tensordict.ndim - 1
        ended = nxt.get(k.done).reshape(tensordict.shape).clone()
        ended.select(time_dim, -1).fill_(True)  # the last step has no following step
        fresh = self.value_network(nxt.select(*self.value_network.in_keys)[ended])
        for key in (k.value_ext, k.value_int):
            v = tensordict.get(key).roll(-1, dims=time_dim)
            v[ended] = fresh.get(key)
            nxt.set(key, v)

    def _check_layout(self, tensordict: TensorDictBase) -> None:
        if tensordict.ndim < 1:
            raise ValueError("DualGAE needs a batch with a time dimension (the last batch dim)")
        traj = tensordict.get(("collector", "traj_ids"), None)
        if tensordict.ndim == 1 and traj is not None and traj.numel() > 1:
            done = tensordict.get(("next", self.tensor_keys.done)).reshape(-1)[:-1]
            jumps = (traj[1:] != traj[:-1]) & ~done
            if bool(jumps.any()):
                raise ValueError(
                    "DualGAE got a flat batch whose trajectories change without an episode end "
                    f"(at {int(jumps.sum())} steps): it would chain steps of different envs. "
                    "Give it the collector's [num_envs, T] batch, before reshape(-1)."
                )

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        params: TensorDictBase | None = None,
        target_params: TensorDictBase | None = None,
    ) -> TensorDictBase:
        """Write the advantages and value targets into ``tensordict`` (see the class docstring).

        As TorchRL's ``GAE``: ``params`` (``TensorDict.from_module(value_network)``
        shaped) are the weights the value network computes V(s) with,
        ``target_params`` those of V(s') (default: ``params``; with
        ``shifted=True`` only the states that end an episode are valued with
        them, the others reuse V(s) of the next step). Gradients flow only with
        ``differentiable=True``."""
        with torch.set_grad_enabled(self.differentiable and torch.is_grad_enabled()):
            return self._estimate(tensordict, params, target_params)

    def _estimate(self, tensordict: TensorDictBase, params, target_params) -> TensorDictBase:
        self._check_layout(tensordict)
        k = self.tensor_keys
        if self.value_network is not None:
            with self._weights(params):
                self.value_network(tensordict)
            with self._weights(params if target_params is None else target_params):
                if self.shifted_values:
                    self._next_values_shifted(tensordict)
                else:
                    self.value_network(tensordict.get("next"))
        nxt = tensordict.get("next")
        missing = [
            key for key in (k.value_ext, k.value_int) if key not in tensordict.keys(True) or key not in nxt.keys(True)
        ]
        missing += [
            ("next", key) for key in (k.reward, k.intrinsic_reward, k.done, k.terminated) if key not in nxt.keys(True)
        ]
        if missing:
            raise KeyError(f"DualGAE: missing keys {missing} in the batch")
        out = dual_gae(
            nxt.get(k.reward).float(),
            nxt.get(k.intrinsic_reward).float(),
            tensordict.get(k.value_ext),
            nxt.get(k.value_ext),
            tensordict.get(k.value_int),
            nxt.get(k.value_int),
            nxt.get(k.done),
            nxt.get(k.terminated),
            gamma_ext=float(self.gamma_ext),
            gamma_int=float(self.gamma_int),
            lmbda=float(self.lmbda),
            beta=float(self.beta),
            episodic_intrinsic=self.episodic_intrinsic,
            time_dim=tensordict.ndim - 1,
        )
        for name in ("advantage", "advantage_ext", "advantage_int", "value_target_ext", "value_target_int"):
            tensordict.set(getattr(k, name), out[name])
        tensordict.set(k.value_target, torch.cat([out["value_target_ext"], out["value_target_int"]], dim=-1))
        return tensordict

    def value_estimate(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase | None = None,
        target_params: TensorDictBase | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """The ``[ext, int]`` value targets of ``tensordict`` (``[..., 2]``): TorchRL's
        ``ValueEstimatorBase.value_estimate``, which its value-based losses call."""
        return self.forward(tensordict, params=params, target_params=target_params).get(self.tensor_keys.value_target)
