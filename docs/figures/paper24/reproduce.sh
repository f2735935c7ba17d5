#!/bin/sh
# Reproduces docs/paper-reproduction.md (paper24, 2 processes, a few minutes). Run from the repository root.
set -e
OUT=docs/figures/paper24
DB=sqlite:///${TMPDIR:-/tmp}/paper24-repro.db
# 1. the iterative procedure in one command: short run, 20 minima x 100 strings, the three experiments
hydra-db tune --system paper24 --n-minima 20 --grid 20,40,60,80,100 --deltas 0.02:0.40:20 --n-directions 20 \
    --seed 0 --processes 2 --out $OUT --no-progress
# 2. a stored run with Table 1 parameters (24 strings per minimum) and the analyses over the store
rm -f ${TMPDIR:-/tmp}/paper24-repro.db
hydra-db explore --db $DB --system paper24 --max-minima 30 --workers 2 --seed 0 --quiet
hydra-db analyze saddles --db $DB --grid 6,12,18,24 --out $OUT/stored --no-progress
hydra-db analyze pairwise --db $DB --out $OUT/stored --no-progress
hydra-db plot disconnectivity --db $DB --out $OUT/stored --levels 24
hydra-db plot network --db $DB --out $OUT/stored
hydra-db plot path 1 --db $DB --out $OUT/stored
