#!/usr/bin/env bash
# The README's figures: docs/{fig1,fig2,fig3,paper-fig1}.png. fig1-fig3 from zswarm run (every
# agent its own process, lockstep), paper-fig1 from the batch simulator's stiff integrator.
# Needs the plot extra (pip install -e ".[plot]"); runs go to a temporary folder.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for s in fig1 fig2 fig3; do
    zswarm run "scenarios/$s.toml" --out "$tmp/$s" > "$tmp/$s.log"
    cp "$tmp/$s/figure.png" "docs/$s.png"
done
zswarm simulate scenarios/paper-fig1.toml --integrator radau --out "$tmp/paper-fig1" \
    > "$tmp/paper-fig1.log"
cp "$tmp/paper-fig1/figure.png" docs/paper-fig1.png
ls -l docs/*.png
