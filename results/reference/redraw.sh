#!/usr/bin/env bash
# Redraw every figure, curve CSV and summary CSV in results/reference/ from the shipped databases, training nothing:
# each figure is drawn from its runs by id (REPRODUCTION.md lists them) or its sweep. Run from the repository root:
#   results/reference/redraw.sh [OUT]      (OUT defaults to results/reference; tests redraw into a scratch folder)
set -euo pipefail
out="${1:-results/reference}"
db="${REFERENCE_DB:-sqlite:///results/reference/ppdac.db}"
settings_db="${SETTINGS_DB:-sqlite:///results/reference/settings-coin2.db}"
ids() { for i in $(seq "$1" "$2"); do printf -- '--run %s ' "$i"; done; }
draw() { local folder="$1"; shift; ppdac plot "$@" --format all --out "$out/$folder" >/dev/null; }
draw fig3a $(ids 97 108) $(ids 115 120) --db "$db"
draw fig3a-penalty $(ids 1 6) $(ids 19 30) --db "$db"
draw fig3b $(ids 121 138) --db "$db"
draw fig3b-penalty $(ids 79 96) --db "$db"
draw fig3c $(ids 139 156) --db "$db"
draw fig3a-authors $(ids 260 264) $(ids 271 275) $(ids 306 330) --db "$db"
draw fig3b-authors $(ids 331 350) $(ids 359 368) --db "$db"
draw fig3c-authors $(ids 223 240) --db "$db"
draw fig3d $(ids 157 174) --db "$db"
draw fig3e $(ids 193 210) --db "$db"
draw fig3f $(ids 175 192) --db "$db"
draw fig3f-authors $(ids 265 270) $(ids 276 287) --db "$db"
draw warehouse $(ids 294 305) --db "$db"
for sweep in 1 2 3 6 7 8 9; do draw . --sweep "$sweep" --db "$db"; done
draw settings-coin2 $(ids 1 10) --db "$settings_db"
