"""The state-value critic V_ψ of the offline label pipeline (the paper's PPO critic).

The label pipeline needs a state-value estimate V_ψ(x) of every state it labels. This package provides the default
one, one job per module:

- :mod:`.features`: the low-dimensional state features the network reads (:func:`~.features.state_features`);
- :mod:`.network`: the MLP :class:`~.network.ValueNetwork`, its :class:`~.network.CriticConfig`, GAE(λ) returns and
  PPO's clipped value loss;
- :mod:`.model`: the callable, saveable :class:`~.model.Critic` and its checkpoint folder;
- :mod:`.train`: :func:`~.train.train_critic`, offline on recorded :class:`~safefilter.data.episode.Episode`
  rollouts.

Pluggable critic:
    The labeller only ever *calls* the critic: ``values = critic(obs_batch)`` with ``obs_batch`` a dict key ->
    array with a leading batch axis B (the keys of :data:`~safefilter.data.episode.OBS_KEYS`, optionally plus
    ``"task_id"`` of shape (B,)) returning a float array of shape (B,). Any callable with that signature — e.g. a
    user critic that also looks at the ``"agentview_rgb"`` images, or the critic of an online PPO run — can replace
    :class:`~.model.Critic` in the labeller.

Time indices follow :mod:`safefilter.data.episode`: an episode visits x_0..x_T and receives r_0..r_{T-1}.
Dependencies: ``torch`` and ``safetensors`` (not :mod:`.features`, which needs only numpy).
"""
