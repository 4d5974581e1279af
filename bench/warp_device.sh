#!/usr/bin/env bash
# warp-lang onto the GPU machine, whose image lacks it: its 150 MB wheel travels in parts (one
# run may bring 64 MiB with the repo), each in its own run on the same held machine.
#   here, once:   bash bench/warp_device.sh split     # .wp0 .. .wpN (git-excluded), 21 MB each
#   there, run k (bringing .wpk):             bash bench/warp_device.sh part k
#   there, after the last (bringing .whl):    bash bench/warp_device.sh install && <command>
# install assembles the wheel in /tmp/wp, checks its sha256 and installs it with the wheels of
# ../shared/tools/device-wheels.sh (.whl) into /tmp/site; then PYTHONPATH=/tmp/site:$PWD.
set -euo pipefail
case "${1:-}" in
  split)
    bash ../shared/tools/device-warp.sh >/dev/null  # downloads the pinned wheel as 4 parts
    t=$(mktemp -d); name=$(cat .wp0/NAME)
    cat .wp0/part.* .wp1/part.* .wp2/part.* .wp3/part.* > "$t/$name"
    cp .wp0/SHA256 "$t/"; (cd "$t" && sha256sum -c --quiet SHA256 && split -b 21M -d -a 1 "$name" part.)
    rm -rf .wp[0-9]; n=0
    for p in "$t"/part.*; do
      mkdir -p .wp$n; mv "$p" .wp$n/
      grep -qx "/.wp$n/" .git/info/exclude || echo "/.wp$n/" >> .git/info/exclude; n=$((n + 1))
    done
    echo "$name" > .wp0/NAME; cp "$t/SHA256" .wp0/; rm -rf "$t"
    echo "$name in $n parts: .wp0 .. .wp$((n - 1))" ;;
  part)
    mkdir -p /tmp/wp && cp ".wp$2"/* /tmp/wp/ && ls /tmp/wp ;;
  install)
    if [ ! -f /tmp/site/.warp-installed ]; then
      name=$(cat /tmp/wp/NAME)
      cat /tmp/wp/part.* > "/tmp/wp/$name"
      (cd /tmp/wp && sha256sum -c --quiet SHA256) || { echo "warp parts damaged or missing"; exit 1; }
      python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site "/tmp/wp/$name" .whl/*.whl > /tmp/pip-warp.log 2>&1 \
        || { tail -20 /tmp/pip-warp.log; exit 1; }
      touch /tmp/site/.warp-installed
    fi ;;
  *) echo "usage: bash bench/warp_device.sh split | part K | install"; exit 2 ;;
esac
