"""XLA's persistent compilation cache, as every entry point's ``--compile_cache`` sets it: its
default folder, its help line, and turning it on."""
import os


def default_compile_cache() -> str:
    """GNC_BRAX_COMPILE_CACHE if set ('' turns the cache off), else ~/.cache/gnc_brax/xla."""
    return os.environ.get("GNC_BRAX_COMPILE_CACHE", "~/.cache/gnc_brax/xla")


COMPILE_CACHE_HELP = ("persistent XLA compilation cache folder, shared by every run of this user "
                      "(it grows by a few MB per distinct program; delete it freely); '' turns "
                      "it off [default: $GNC_BRAX_COMPILE_CACHE, else ~/.cache/gnc_brax/xla]")


def use_compile_cache(folder: str) -> None:
    """XLA's persistent compilation cache in ``folder`` ('' turns it off)."""
    if folder:
        import jax
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
