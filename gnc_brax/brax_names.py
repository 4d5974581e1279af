"""Brax's SAC argument names -> ours, for ``gnc_brax.train``'s keywords and ``train.py``'s flags
alike (``--discounting`` is ``--gamma``). Where Brax's default differs from Table 1's, ours
stands."""
from gnc_brax.errors import ConfigError

BRAX_NAMES = {"learning_rate": ("lr_actor", "lr_critic"), "discounting": ("gamma",),
              "normalize_observations": ("normalize_obs",), "min_replay_size": ("learning_starts",),
              "max_replay_size": ("buffer_size",), "reward_scaling": ("reward_scale",)}


def _sac_network_keywords(factory) -> dict:
    """The keywords a ``network_factory`` gives Brax's ``make_sac_networks``: Playground's
    config holds them as a mapping, its notebooks as ``functools.partial(make_sac_networks,
    **those)``; any other function builds networks we would not train."""
    import functools  # lazy: rare
    if isinstance(factory, functools.partial) and getattr(
            factory.func, "__name__", "") == "make_sac_networks" and not factory.args:
        return dict(factory.keywords)
    if hasattr(factory, "items") and not callable(factory):
        return dict(factory.items())
    raise ConfigError(f"network_factory {factory!r}: a function that builds Brax's networks "
                      f"has no meaning here; give make_sac_networks' keywords (Playground's "
                      f"config does: {{'q_network_layer_norm': True}}) or hidden_size, "
                      f"critic_layers, policy_layers, layer_norm")


def _network_settings(keywords: dict) -> dict:
    """``make_sac_networks``' keywords -> our settings (Brax uses one ``hidden_layer_sizes``
    for the policy and the Q networks, and LayerNorm before each hidden activation, as
    ``networks.MLP``)."""
    ours = {}
    for key, value in keywords.items():
        if key == "q_network_layer_norm":
            ours["layer_norm"] = value
        elif key == "policy_network_layer_norm" and value is False:
            continue
        elif key == "hidden_layer_sizes" and len(set(value)) == 1:
            ours.update(hidden_size=int(value[0]), critic_layers=len(value),
                        policy_layers=len(value))
        elif key == "activation" and getattr(value, "__name__", "") == "relu":
            continue
        else:
            why = {"policy_network_layer_norm": "the policy has no LayerNorm here",
                   "hidden_layer_sizes": "layers here are of one width (hidden_size)",
                   "activation": "the networks here use ReLU (Appendix E)"}.get(
                       key, "make_sac_networks takes no such keyword we know")
            raise ConfigError(f"network_factory's {key}={value!r}: {why}")
    return ours


def playground_keys(values: dict) -> dict:
    """``values`` (keywords, None for not given) with the keys of Playground's
    ``brax_sac_config`` that are not one of our flags made ours: ``action_repeat`` 1 (each
    action stepped once, as here) is dropped and another refused; ``network_factory``'s
    keywords become hidden_size, critic_layers, policy_layers and layer_norm (refused beside
    one of those); ``num_resets_per_eval`` (Brax's PPO's; its SAC takes none) is refused."""
    values = dict(values)
    repeat = values.pop("action_repeat", None)
    if repeat is not None and repeat != 1:
        raise ConfigError(f"action_repeat {repeat!r}: gnc_brax steps the env once per action; "
                          f"give 1 (or leave it out), or lower the env's ctrl_dt")
    resets = values.pop("num_resets_per_eval", None)
    if resets is not None:
        raise ConfigError(f"num_resets_per_eval {resets!r} is Brax's PPO's (its SAC takes none): "
                          f"gnc_brax redraws every env's start state each epoch; leave it out")
    factory = values.pop("network_factory", None)
    if factory is not None:
        for key, value in _network_settings(_sac_network_keywords(factory)).items():
            if values.get(key) is not None:
                raise ConfigError(f"network_factory and {key} both set {key}: give one")
            values[key] = value
    return values
