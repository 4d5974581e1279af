"""The name results folders carry for this machine: ``python3 bench/machine_name.py [--cpu]``.

The first GPU's name where ``nvidia-smi`` lists one (unless ``--cpu``), else the CPU's model,
family and model numbers and widest vector ISA (``amd-epyc-f25m1-avx2``): what decides its bits.
"""
import re
import subprocess
import sys


def gpu_name() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True).stdout.strip().splitlines()
    except OSError:
        return ""
    return re.sub(r"[^a-z0-9]+", "-", out[0].lower()).strip("-") if out else ""


def cpu_name() -> str:
    info = open("/proc/cpuinfo").read()
    get = lambda key: (re.search(rf"^{key}\s*:\s*(.*)$", info, re.M) or [None, "x"])[1]
    name = re.sub(r"[^a-z0-9]+", "-", get("model name").lower()).strip("-")
    return f"{name}-f{get('cpu family')}m{get('model')}-{'avx512' if 'avx512f' in info else 'avx2'}"


if __name__ == "__main__":
    print(("" if "--cpu" in sys.argv[1:] else gpu_name()) or cpu_name())
