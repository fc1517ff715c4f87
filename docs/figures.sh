#!/usr/bin/env bash
# The README's figures: docs/{fig1,fig2,fig3,formation,consensus,paper-fig1,fig1-bases,
# fig1-bases-off}.png. fig1-fig3 and the built-in laws' formation and consensus from zswarm
# run (every agent its own process, lockstep), paper-fig1 from the batch
# simulator's stiff integrator, fig1-bases through the ROS 2 bridge (realtime).
# Needs the plot extra (pip install -e ".[plot]"); runs go to a temporary folder.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for s in fig1 fig2 fig3 formation consensus; do
    zswarm run "scenarios/$s.toml" --out "$tmp/$s" > "$tmp/$s.log"
    cp "$tmp/$s/figure.png" "docs/$s.png"
done
zswarm simulate scenarios/paper-fig1.toml --integrator radau --out "$tmp/paper-fig1" \
    > "$tmp/paper-fig1.log"
cp "$tmp/paper-fig1/figure.png" docs/paper-fig1.png
# fig1-bases through the bridge to rehearsal robots on ROS 2 (the ros2 extra), with the
# barrier and without it (fig1's own 3.3 m/s then): docs/fig1-bases{,-off}.png
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-77}"
sed 's/filter = "barrier"/filter = "off"/; s/^name = "fig1-bases"/name = "fig1-bases-off"/' \
    scenarios/fig1-bases.toml > "$tmp/fig1-bases-off.toml"
cp scenarios/fig1-bases.toml "$tmp/fig1-bases.toml"
for s in fig1-bases-off fig1-bases; do
    zswarm robots ros2 "$tmp/$s.toml" --rate 30 --latency 0.04 --cmd-timeout 0.1 \
        > "$tmp/$s-robots.log" 2>&1 &
    robots=$!
    zswarm run "$tmp/$s.toml" --mode realtime --world ros2 --out "$tmp/$s" > "$tmp/$s.log"
    kill -INT "$robots"
    wait "$robots"
    cp "$tmp/$s/figure.png" "docs/$s.png"
done
ls -l docs/*.png
