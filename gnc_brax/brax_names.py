"""Brax's SAC argument names -> ours, for ``gnc_brax.train``'s keywords and ``train.py``'s flags
alike (``--discounting`` is ``--gamma``). Where Brax's default differs from Table 1's, ours
stands."""
BRAX_NAMES = {"learning_rate": ("lr_actor", "lr_critic"), "discounting": ("gamma",),
              "normalize_observations": ("normalize_obs",), "min_replay_size": ("learning_starts",),
              "max_replay_size": ("buffer_size",), "reward_scaling": ("reward_scale",)}
