"""Imports of brax and MJX without their start-up noise."""
import contextlib
import io
import warnings


@contextlib.contextmanager
def quiet_imports():
    """MJX prints 'Failed to import warp' where its optional warp backend is missing, and Brax
    warns that its pipelines are unmaintained (we use only its MJX envs); neither is news to
    our users."""
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*not actively being maintained.*")
        yield
