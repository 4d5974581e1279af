"""Every file a run writes and reads back, each through its schema, and nothing of run kinds,
the console or signals.

``schemas`` (the pydantic schema of each file read back), ``runlog`` (config.json, metrics.jsonl
and the run's identity), ``manifest`` (what we wrote in a folder, entered before it is written:
all that is ever deleted), ``runfolder`` (the folder claimed: lock, overwrite), ``checkpoint``
(written in the background, verified on restore), ``resumed`` (a folder's config.json read once
into what its resume needs, every resume rule), ``members`` (a sweep's member folders),
``provenance`` (versions, commit, devices), ``compile_times``, and the offline ``datasets``
(D4RL's HDF5 layout; Minari's folders in ``minari``).
"""
