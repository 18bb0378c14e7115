"""The twin C51 critic and the policy base that FastTD3 and FastSAC share (normalisers, critic, target, keys)."""

from collections import OrderedDict
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_fasttd3.common.distributional import expectation, fit_support_, gaussian_logits, make_support, tilted_logits
from sb3_fasttd3.common.fused import fused_dtypes, mlp_forward
from sb3_fasttd3.common.normalization import ObservationNormalizer
from sb3_fasttd3.common.simba import make_network

#: Default network sizes: the paper's MLPs; SimbaV2's recommended widths and blocks (the FastTD3 reference's recipe)
DEFAULT_NET_ARCH = {
    "mlp": {"pi": [512, 256, 128], "qf": [1024, 512, 256]},
    "simbav2": {"pi": [256], "qf": [512, 512]},
}
#: (actor key, critic-only key) pairs of the asymmetric Dict observations of common simulators:
#: MuJoCo Playground and EnvPool's Playground ports, then IsaacLab
ASYMMETRIC_KEY_CONVENTIONS = (("state", "privileged_state"), ("policy", "critic"))
#: Standard deviation of the critics' initial distribution, as a share of the support's width
INITIAL_DISTRIBUTION_WIDTH = 0.05


class FastActor(BasePolicy):
    """
    Base of the actors: an SB3 ``BasePolicy`` (``actor.predict(obs)`` works as for SB3's actors) that
    holds the policy's observation normaliser. ``forward`` takes observations already preprocessed and
    normalised (which the algorithms compute once per batch for all networks); ``_predict`` raw ones.

    :param observation_space: The observation space (its actor keys are read)
    :param action_space: The action space
    :param features_extractor: Network to extract features from the actor's observation keys
    :param obs_normalizer: The policy's observation normaliser
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        obs_normalizer: ObservationNormalizer,
        fused: frozenset[th.dtype] = frozenset(),
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=False, squash_output=True
        )
        self.obs_normalizer = obs_normalizer
        self.fused = fused
        self.action_dim = get_action_dim(action_space)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # For actor.save() / Actor.load(): SB3's BasePolicy adds normalize_images, which the actors do not take
        # (the normaliser preprocesses); the extractor and the normaliser go in as modules, as in SB3's TD3 actor
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            features_extractor=self.features_extractor,
            obs_normalizer=self.obs_normalizer,
            fused=self.fused,
        )

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """:return: Actions scaled to [-1, 1], ``[batch, action_dim]``, of preprocessed, normalised observations."""
        raise NotImplementedError

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # Only the actor keys are read: critic-only (privileged) observations never reach the actor
        return self(self.obs_normalizer(observation), deterministic)


class DistributionalCritic(BaseModel):
    """
    ``n_critics`` independent C51 critics ("twins"): each maps ``(features(obs), action)`` to logits
    over the fixed support ``linspace(v_min, v_max, num_atoms)``. Unlike SB3's critics, it takes
    observations already preprocessed and normalised (by the policy's :class:`ObservationNormalizer`,
    once for all networks).

    :param observation_space: The observation space (its critic keys are read)
    :param action_space: The action space
    :param net_arch: Hidden layer sizes
    :param features_extractor: Network to extract features from the critic's observation keys
    :param features_dim: Number of features
    :param activation_fn: Activation after each hidden layer
    :param num_atoms: Number of atoms of the support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param n_critics: Number of independent critics
    :param share_features_extractor: Whether the features extractor is the actor's (then the critic
        loss does not train it, as in SB3's TD3)
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    :param network: ``"mlp"`` or ``"simbav2"`` (see :func:`~sb3_fasttd3.common.simba.make_network`)
    :param simnorm_group_size: SimNorm on the penultimate features, with groups of this size (None: none)
    :param simnorm_layer_norm: A LayerNorm before the MLP's SimNorm (see :func:`~sb3_fasttd3.common.simba.make_network`)
    :param initial_value: The MLP critics' expected value at initialisation (see :class:`FastPolicy`'s
        ``critic_initial_value``); None: PyTorch's initialisation
    """

    support: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module],
        num_atoms: int,
        v_min: float,
        v_max: float,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        fused: frozenset[th.dtype] = frozenset(),
        network: str = "mlp",
        simnorm_group_size: int | None = None,
        initial_value: float | None = None,
        simnorm_layer_norm: bool = True,
    ):
        super().__init__(observation_space, action_space, features_extractor=features_extractor, normalize_images=False)
        self.n_critics = n_critics
        self.share_features_extractor = share_features_extractor
        self.fused = fused
        action_dim = get_action_dim(action_space)
        self.q_networks = nn.ModuleList(
            make_network(
                network,
                features_dim + action_dim,
                num_atoms,
                net_arch,
                activation_fn,
                simnorm_group_size,
                simnorm_layer_norm=simnorm_layer_norm,
            )
            for _ in range(n_critics)
        )
        self.register_buffer("support", make_support(v_min, v_max, num_atoms))
        self.network = network
        if initial_value is not None:
            # PyTorch's initialisation starts near the support's midpoint, which bootstrapped targets unlearn only
            # by gamma per target update
            self.start_from(gaussian_logits(self.support, initial_value, INITIAL_DISTRIBUTION_WIDTH * (v_max - v_min)))

    @th.no_grad()
    def start_from(self, logits: th.Tensor) -> None:
        """
        Set the MLP critics' output biases to ``logits``: the distribution every critic starts from, up to what
        its initial weights add per input (SimbaV2 critics keep their own head).

        :param logits: Log-probabilities over the support, ``(num_atoms,)``
        """
        if self.network == "mlp":
            for q_network in self.q_networks:
                q_network[-1].bias.copy_(logits)

    def features(self, obs: PyTorchObs) -> th.Tensor:
        """:return: The features of preprocessed, normalised observations."""
        if self.share_features_extractor:
            with th.no_grad():
                return self.features_extractor(obs)
        return self.features_extractor(obs)

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        :param obs: Preprocessed, normalised observations (``policy.obs_normalizer(obs, dtype)``)
        :param actions: Actions scaled to [-1, 1], ``[batch, action_dim]``
        :return: Logits in float32 (also under bf16 autocast), ``[n_critics, batch, num_atoms]``
        """
        features = self.features(obs)
        actions = actions.to(features.dtype)
        # Softmax, projection and cross-entropy downstream stay in float32
        return th.stack([mlp_forward(q_network, features, actions, fused=self.fused) for q_network in self.q_networks]).float()

    def q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: Expected values of every twin, ``[n_critics, batch]``"""
        return expectation(self(obs, actions).softmax(dim=-1), self.support)


def key_convention(observation_space: spaces.Space) -> tuple[str, str] | None:
    """:return: The pair of :data:`ASYMMETRIC_KEY_CONVENTIONS` whose both keys the space has, if any."""
    if not isinstance(observation_space, spaces.Dict):
        return None
    return next((pair for pair in ASYMMETRIC_KEY_CONVENTIONS if set(pair) <= set(observation_space.spaces)), None)


def resolve_observation_keys(
    observation_space: spaces.Space, actor_keys: list[str] | None, critic_only_keys: list[str] | None
) -> tuple[list[str] | None, list[str]]:
    """
    Decide which observation keys feed the actor (and the critic) and which feed only the critic.

    Box spaces have no keys (``None, []``). For Dict spaces, given keys are checked and a missing
    side defaults to the other keys of the space. When neither is given, a simulator convention
    applies only when its whole pair is present (``state`` + ``privileged_state``: MuJoCo Playground
    and EnvPool's ports; ``policy`` + ``critic``: IsaacLab): its second key feeds only the critic and
    every other key both networks; otherwise every key feeds both networks. No key is ever left out.

    :raises ValueError: Naming unknown keys, keys on both sides or an empty actor input
    """
    if not isinstance(observation_space, spaces.Dict):
        if actor_keys is not None or critic_only_keys is not None:
            raise ValueError("actor_keys and critic_only_keys need a Dict observation space")
        return None, []
    keys = list(observation_space.spaces)
    if actor_keys is None and critic_only_keys is None:
        convention = key_convention(observation_space)
        critic_only_keys = [] if convention is None else [convention[1]]
    if actor_keys is None:
        actor_keys = [key for key in keys if key not in critic_only_keys]  # type: ignore[operator]
    if critic_only_keys is None:
        critic_only_keys = [key for key in keys if key not in actor_keys]
    actor_keys, critic_only_keys = list(actor_keys), list(critic_only_keys)
    unknown = [key for key in actor_keys + critic_only_keys if key not in keys]
    if unknown:
        raise ValueError(f"Observation keys {unknown} are not in the observation space (keys: {keys})")
    both = sorted(set(actor_keys) & set(critic_only_keys))
    if both:
        raise ValueError(f"Observation keys {both} are given both as actor keys and as critic-only keys")
    if not actor_keys:
        raise ValueError(f"The actor needs at least one observation key (keys: {keys}, critic-only: {critic_only_keys})")
    return actor_keys, critic_only_keys


def subspace(observation_space: spaces.Space, keys: list[str] | None) -> spaces.Space:
    """:return: The part of the observation space named by ``keys``, in their order (the whole space for ``None``)."""
    if keys is None:
        return observation_space
    return spaces.Dict(OrderedDict((key, observation_space[key]) for key in keys))  # type: ignore[index]


class FastPolicy(BasePolicy):
    """
    Base policy of this package's algorithms: an actor (made by :meth:`make_actor`), the twin C51
    critic with its Polyak target, and the observation normaliser, which preprocesses observations
    as SB3 does (one-hot Discrete and MultiDiscrete parts...) and standardises their Box parts with
    running statistics, once for all networks. Each network then applies its SB3 features
    extractor to the observation keys it sees.

    With a Dict observation space the actor reads its actor keys only (during training and in
    ``predict``) and the critic the actor keys plus the critic-only keys (asymmetric actor-critic);
    see :func:`resolve_observation_keys`.

    :param observation_space: Observation space: Box, Discrete, MultiDiscrete, MultiBinary (not
        images), or a Dict of them
    :param action_space: Action space (a Box of any shape)
    :param lr_schedule: Learning rate schedule (its value at progress 1 sets the optimisers' initial rate)
    :param num_atoms: Number of atoms of the critic's support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param net_arch: Hidden sizes: ``dict(pi=[...], qf=[...])``, or one list for both networks; for
        SimbaV2 one width per block. Default: ``dict(pi=[512, 256, 128], qf=[1024, 512, 256])`` (MLP),
        ``dict(pi=[256], qf=[512, 512])`` (SimbaV2)
    :param activation_fn: Activation function of both networks (MLP)
    :param network: ``"mlp"`` or ``"simbav2"`` (:mod:`~sb3_fasttd3.common.simba`; default: the policy's
        ``default_network``, ``"simbav2"`` for the ``SimbaV2Policy`` aliases)
    :param simnorm: SimNorm on the penultimate features: a group size for both networks, or
        ``dict(pi=..., qf=...)`` for either; None: no SimNorm
    :param simnorm_layer_norm: A LayerNorm before the MLPs' SimNorm (the reference's layout; ``False``: the layout
        of checkpoints of format 3, which load with it)
    :param features_extractor_class: SB3 features extractor of each network, built on the part of the
        observation space that network sees (default: ``FlattenExtractor``, ``CombinedExtractor`` for Dict spaces)
    :param features_extractor_kwargs: Keyword arguments of the features extractor
    :param share_features_extractor: The critic uses the actor's features extractor, which only the
        actor loss trains (as in SB3's TD3); needs the critic to see the actor's keys only
    :param normalize_images: Accepted for SB3's policy API (image observations are refused)
    :param n_critics: Number of independent critics (2: the twins)
    :param normalize_obs: Standardise the Box parts of observations with running statistics
    :param actor_keys: Dict observations: keys that feed the actor (and the critic).
        Default: see :func:`resolve_observation_keys`
    :param critic_only_keys: Dict observations: keys that feed only the critic (privileged state)
    :param fuse_linear_relu: Fused Linear+ReLU kernels on CPU: ``None`` where they pay (bf16), ``True``
        also in float32, ``False`` never (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    :param optimizer_class: Optimiser of both networks (AdamW by default)
    :param optimizer_kwargs: Optimiser arguments other than the learning rate.
        With AdamW, ``weight_decay`` defaults to 0.1; with Adam or AdamW, ``fused`` defaults to True
    :param critic_initial_value: The MLP critics' expected value at initialisation: their output biases
        start as the logits of a Gaussian on the support centred there (std 5% of the support's width).
        ``None`` (the default): PyTorch's initialisation, which starts them near the support's midpoint
        (500 for ``[-250, 1250]``); the bootstrapped targets unlearn that by a factor ``gamma`` per
        ``1 / tau`` updates. Measured on HalfCheetah (benchmarks/README.md, "Learning across seeds"), starting
        at 0 made the early actor aggressive and more seeds flipped onto their backs, so it is not the default.
        A fitted support (``v_min="auto"``) starts its critics in its own way (:meth:`fit_support_`).
        SimbaV2 critics keep their own head
    """

    actor: FastActor
    critic: DistributionalCritic
    critic_target: DistributionalCritic
    #: The network of the policy when ``network`` is not given (the SimbaV2 aliases set ``"simbav2"``)
    default_network = "mlp"

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        num_atoms: int,
        v_min: float,
        v_max: float,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        network: str | None = None,
        simnorm: int | dict[str, int] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = False,
        normalize_images: bool = False,
        n_critics: int = 2,
        normalize_obs: bool = True,
        actor_keys: list[str] | None = None,
        critic_only_keys: list[str] | None = None,
        fuse_linear_relu: bool | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
        critic_initial_value: float | None = None,
        simnorm_layer_norm: bool = True,
    ):
        optimizer_kwargs = dict(optimizer_kwargs or {})
        if optimizer_class is th.optim.AdamW:
            # SimbaV2 keeps its weights on the unit sphere and learns scalers and LERP rates, which a decay would
            # pull toward 0: its paper and every SimbaV2 recipe use none
            optimizer_kwargs.setdefault("weight_decay", 0.0 if (network or self.default_network) == "simbav2" else 0.1)
        if optimizer_class in (th.optim.Adam, th.optim.AdamW):
            # One kernel per step for all parameters, with the step count kept on the device (no host sync)
            optimizer_kwargs.setdefault("fused", True)
        if features_extractor_class is None:
            features_extractor_class = CombinedExtractor if isinstance(observation_space, spaces.Dict) else FlattenExtractor
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        self.network = network or self.default_network
        self.net_arch = DEFAULT_NET_ARCH[self.network] if net_arch is None else net_arch
        self.activation_fn = activation_fn
        self.simnorm = simnorm
        self.simnorm_layer_norm = simnorm_layer_norm
        groups = simnorm if isinstance(simnorm, dict) else {"pi": simnorm, "qf": simnorm}
        self.actor_simnorm, self.critic_simnorm = groups.get("pi"), groups.get("qf")
        self.n_critics = n_critics
        self.normalize_obs = normalize_obs
        self.share_features_extractor = share_features_extractor
        self.fuse_linear_relu = fuse_linear_relu
        self.fused = fused_dtypes(fuse_linear_relu)
        self.action_dim = get_action_dim(action_space)
        self.num_atoms, self.v_min, self.v_max = num_atoms, v_min, v_max
        self.critic_initial_value = critic_initial_value

        self.actor_keys, self.critic_only_keys = resolve_observation_keys(observation_space, actor_keys, critic_only_keys)
        if share_features_extractor and self.critic_only_keys:
            raise ValueError(
                f"share_features_extractor=True needs the critic to see the actor's keys only, "
                f"but it also sees the critic-only keys {self.critic_only_keys}"
            )
        actor_arch, self.critic_arch = get_actor_critic_arch(self.net_arch)
        # Preprocessing and running statistics of every key, shared by the networks (and applied once per batch)
        self.obs_normalizer = ObservationNormalizer(observation_space, normalize_obs)
        self.actor = self.make_actor(self.make_features_extractor(self.actor_keys), actor_arch)
        self.critic = self.make_critic(self.actor.features_extractor if share_features_extractor else None)
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_target.set_training_mode(False)

        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        # A shared features extractor is trained by the actor loss only
        critic_parameters = [
            parameter
            for name, parameter in self.critic.named_parameters()
            if not (share_features_extractor and name.startswith("features_extractor."))
        ]
        self.critic.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            critic_parameters, lr=lr_schedule(1), **self.optimizer_kwargs
        )
        # Action bounds as tensors, to unscale actions on the device during rollouts
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32).flatten(), persistent=False)
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32).flatten(), persistent=False)

    def fit_support_(self, bounds: th.Tensor, untrained: bool) -> None:
        """
        Fit the critics' support to ``bounds`` (:func:`~sb3_fasttd3.common.distributional.fit_support_`). Untrained
        MLP critics (and their targets) then start with an expected value halfway between 0, the value after a
        termination, and the support's top, ``r_max / (1 - gamma)``: above 0 wherever a reward seen is positive.
        From a fitted support's midpoint, which lies below 0 where the rewards seen reach lower than higher, critics
        value ending an episode above living on (Ant-v5: benchmarks/README.md, "Defaults across the MuJoCo v5 suite").

        :param bounds: ``(v_min, v_max)``, ``(2,)`` (:func:`~sb3_fasttd3.common.distributional.fitted_support_bounds`)
        :param untrained: Whether the critics have made no gradient step yet
        """
        fit_support_(self.critic.support, self.critic_target.support, bounds, untrained)
        if untrained:
            # The most uniform distribution with that expectation: the first targets move it as easily as they
            # move PyTorch's near-uniform start (which it is where the support's bottom is 0)
            logits = tilted_logits(self.critic.support, self.critic.support[-1].item() / 2)
            self.critic.start_from(logits)
            self.critic_target.start_from(logits)

    def make_features_extractor(self, keys: list[str] | None = None) -> BaseFeaturesExtractor:  # type: ignore[override]
        """:return: A features extractor of the observation keys ``keys`` (all of a non-Dict space for ``None``)."""
        return self.features_extractor_class(subspace(self.observation_space, keys), **self.features_extractor_kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor, net_arch: list[int]) -> FastActor:
        """:return: The actor network, reading ``features_extractor``'s features of the normalised actor keys."""
        raise NotImplementedError

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor._predict(observation, deterministic)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> DistributionalCritic:
        """:return: A twin C51 critic, with ``features_extractor`` (shared) or a new one of the critic's keys."""
        critic_keys = None if self.actor_keys is None else self.actor_keys + self.critic_only_keys
        extractor = self.make_features_extractor(critic_keys) if features_extractor is None else features_extractor
        return DistributionalCritic(
            self.observation_space,
            self.action_space,
            net_arch=self.critic_arch,
            features_extractor=extractor,
            features_dim=extractor.features_dim,
            activation_fn=self.activation_fn,
            num_atoms=self.num_atoms,
            v_min=self.v_min,
            v_max=self.v_max,
            n_critics=self.n_critics,
            share_features_extractor=features_extractor is not None,
            fused=self.fused,
            network=self.network,
            simnorm_group_size=self.critic_simnorm,
            initial_value=self.critic_initial_value,
            simnorm_layer_norm=self.simnorm_layer_norm,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                lr_schedule=self._dummy_schedule,
                num_atoms=self.num_atoms,
                v_min=self.v_min,
                v_max=self.v_max,
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                network=self.network,
                simnorm=self.simnorm,
                simnorm_layer_norm=self.simnorm_layer_norm,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
                share_features_extractor=self.share_features_extractor,
                n_critics=self.n_critics,
                normalize_obs=self.normalize_obs,
                actor_keys=self.actor_keys,
                critic_only_keys=self.critic_only_keys or None,
                fuse_linear_relu=self.fuse_linear_relu,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                critic_initial_value=self.critic_initial_value,
            )
        )
        return data

    def describe_keys(self) -> str:
        """:return: Which observation keys each network sees, in words (for the verbose log)."""
        if self.actor_keys is None:
            return "the actor and the critic see the whole observation"
        convention = key_convention(self.observation_space)
        rule = (
            f" (the {convention[0]}/{convention[1]} convention)"
            if convention and self.critic_only_keys == [convention[1]]
            else ""
        )
        return f"the actor sees the keys {self.actor_keys}; the critic sees them and {self.critic_only_keys}{rule}"

    # ------------------------------------------------------------------ inputs and acting

    def update_normalizer(self, obs: PyTorchObs) -> None:
        """Merge a batch of raw rollout observations into the running statistics."""
        self.obs_normalizer.update(obs)

    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def unscale_action_tensor(self, scaled_action: th.Tensor) -> th.Tensor:
        """Map actions from [-1, 1] to the action space's ``[low, high]`` (torch twin of ``unscale_action``)."""
        return self.action_low + 0.5 * (scaled_action + 1.0) * (self.action_high - self.action_low)

    def set_training_mode(self, mode: bool) -> None:
        """Put the actor and the critic in training (``True``) or evaluation mode; the critic target stays in evaluation."""
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode
