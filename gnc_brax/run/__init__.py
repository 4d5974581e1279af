"""The host side of a run: what happens between the compiled programs, over the records
(``gnc_brax.records``) beneath it.

``host_loop`` (the one host loop: every run, a single one as a batch of one), ``kind`` (what a
run kind says between epochs), ``runner`` (one online run's kind: unvmapped, data parallel),
``driver`` (the loop's clock, checkpoints, signals and non-finite stop), ``programs`` (the
compiled programs and their timing), ``interrupts`` (SIGINT/SIGTERM at any moment),
``console`` (plain lines or a progress bar; a heartbeat; a closed output's lines kept in the run
folder's console.log) and ``entry`` (what every entry point does with an error: one line, its
exit code).
"""
