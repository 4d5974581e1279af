"""The host side of a run: what happens between the compiled programs.

``host_loop`` (the one host loop: every run, a single one as a batch of one), ``runner`` (one
online run's job: unvmapped, data parallel), ``driver`` (the loop's clock, checkpoints, signals
and non-finite stop), ``checkpoint``
(written in the background, verified on restore), ``runfolder`` (the folder claimed: lock,
overwrite), ``manifest`` (what we wrote in a folder, entered before it is written: all that is
ever deleted), ``records`` (the schema of each file read back), ``runlog`` (config.json,
metrics.jsonl and the run's identity), ``provenance``
(versions, commit, devices), ``programs`` (the compiled programs and their timing),
``distributed`` (devices and processes), ``epoch_progress`` (how far a compiled CPU epoch is,
from inside it), ``interrupts`` (SIGINT/SIGTERM at any moment) and
``console`` (plain lines or a progress bar; a heartbeat; a closed output's lines kept in the run
folder's console.log).
"""
