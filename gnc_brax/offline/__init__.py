"""Offline RL on fixed datasets: GNC-BC (Sec. 4.4, App. G) and the baselines TD3+BC, IQL and
BCQ, each a pure update compiled into a ``lax.scan`` with traced hyperparameters, like the online
loop (``gnc_brax.offline_loop``, configured by ``gnc_brax.offline_config``).
``python train.py --offline DATASET.hdf5 --algo gnc-bc`` runs them (``cli``); ``collect`` and
``make_cli`` make datasets from our own policies (``python -m gnc_brax.datasets make``)."""
