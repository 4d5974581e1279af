"""The registry: every algorithm name, the family module that serves it. Adding an algorithm is
one module (see ``base``) and one line here."""
from gnc_brax.agents import bcq, iql, sac, td3, td3_bc

FAMILIES = (sac, td3, td3_bc, iql, bcq)
REGISTRY = {algo: family for family in FAMILIES for algo in family.ALGOS}
ONLINE_ALGOS = tuple(a for a, f in REGISTRY.items() if f.ONLINE)
OFFLINE_ALGOS = tuple(a for a, f in REGISTRY.items() if not f.ONLINE)


def family(algo: str):
    """The module of ``algo`` (``KeyError`` for an unknown name: callers check first)."""
    return REGISTRY[algo]
