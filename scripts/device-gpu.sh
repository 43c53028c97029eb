#!/usr/bin/env bash
# On the device machine (no internet, no mujoco/mjx/warp/metaworld): install them from parts carried one call
# at a time, then measure the MJX environments and the pipeline on the GPU.
#   Locally: scripts/device-gpu.sh pack   (downloads the Python 3.12 wheels, unpacks them, xz, parts that each
#            fit one call beside the working tree; `repart` cuts the same archives anew when the tree has grown)
#   Device, back-to-back calls on a warm machine (a machine goes back ~30 s after a call):
#     carry .device-p0, then .device-p1, ... (every one pack made) -> device-gpu.sh receive   (each stays on the
#     machine, ignored; the MetaWorld archive, Warp's CPU compiler and metaworld, is optional for Adroit jobs)
#     carry .device     -> device-gpu.sh setup   (joins the parts, checks them against .device/parts.sha256,
#                                                 unpacks, installs the afro wheel)
#     (when .device has grown past a call beside the tree: `device-gpu.sh fit` here first moves its largest files,
#      cut where larger than a call, into part folders, and says what to carry)
#     (one folder per call: a call carries at most 64 MiB with the working tree, ~23 MiB)
#     then device-gpu.sh bench | bench-eval [ARGS] | parallel | protocol TASK | protocol-start TASK (these but
#     bench-eval need the MetaWorld archive)
#     or   BUDGET=S NO_EVAL=1 device-gpu.sh experts-start adroit-door adroit-pen, then experts-wait SECONDS calls
#          (CACHES=1 on the last returns the compiled kernels; put them in .device/ for the next machine's setup,
#          and the returned TASK.tar in .device/experts/: the next machine's experts-start resumes from it)
#   realworld needs only the wheel: carry .device (wheel + blocks.mcap) -> device-gpu.sh realworld
set -uo pipefail
OUT=${OUT:-/tmp/afro-out}
SITE=$PWD/.device-site
what=${1:-}
export PYTHONPATH=$SITE AFRO_HOME=$PWD/.device-home JAX_COMPILATION_CACHE_DIR=$PWD/.device-home/jax-cache
mkdir -p "$OUT"

# A Warp kernel cache compiled here, cut to what a GPU loads: CUBIN and metadata (sources, objects, link inputs
# and CPU builds stay here).
# Takes the cache or its version folder: module folders are found by type, not depth (their files are named wp_*
# too).
trim_kernel_cache() {
  find "$1" \( -name '*.o' -o -name '*.cpp' -o -name '*.cu' \) -delete
  find "$1" -type d -name lto -prune -exec rm -rf {} +
  find "$1" -type d -name 'wp_*' | while read -r d; do compgen -G "$d/*.cubin" > /dev/null || rm -rf "$d"; done
}

# Every pretraining's and every policy's point-cloud encoder as a small PyTorch-named file beside its checkpoint,
# so archive_results brings it back without the checkpoint: the object probe
# (scripts/probe_object.py) compares what end-to-end DP3 and fine-tuning learned with the frozen encoders.
# Re-exported when the checkpoint is newer (a policy still training is exported as it stands).
export_encoders() {
  find "$1" -name last.safetensors \( -path '*/policy/*' -o -path '*/pretrain-*' \) | while read -r ck; do
    out=$(dirname "$ck")/encoder.safetensors
    [ "$out" -nt "$ck" ] && continue
    # A pretraining stopped at its time limit (PRETRAIN_SECONDS) is not the pretrained encoder: none is
    # exported until it is done, so the filed results hold no half-trained one.
    case $ck in */pretrain-*) checkpoint_done "$ck" || { rm -f "$out"; continue; } ;; esac
    python3 -m afro export encoder "$ck" --out "$out" < /dev/null > /dev/null 2>> "$1/export.log" \
      || echo "the encoder export of $ck failed ($1/export.log)"
  done
}
# Everything of a runs folder but the checkpoints (the reference U-Net's are gigabytes), as one archive
# $OUT/runs.tgz (the device's file return refuses deep folders); the encoders alone come along (above).
archive_results() {
  export_encoders "$1"
  (cd "$1" && find . -type f \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' -o -name '*.csv' \
    -o -name '*.png' -o -name '*.svg' -o -name '*.toml' -o -name '*.log' -o -name '*.txt' \
    -o -name encoder.safetensors \) -print0 | tar --null -czf "$OUT/runs.tgz" -T -)
}
# return_archive NAME TAR-ARGS...: $OUT/NAME (tar.xz, threads on every core), cut into NAME.part00, ... where it
# is over a returned file's 16 MiB (join them here with `cat NAME.part* > NAME`).
return_archive() {
  local name=$1; shift
  tar -cf - "$@" 2>/dev/null | xz -6 -T0 > "$OUT/$name"
  if [ "$(stat -c %s "$OUT/$name")" -gt $(( 16 * 1048576 )) ]; then
    split -b $(( 15 * 1048576 )) -d "$OUT/$name" "$OUT/$name.part" && rm "$OUT/$name"
  fi
}
# The variants of a variants file (variants-start, pair-after): one "NAME ARGS..." line each, blank and comment
# lines left out.
variant_lines() { grep -Ev '^[[:space:]]*(#|$)' "$1"; }
# The carried files named PATTERN, in .device or in a part folder `fit` moved them to.
device_files() { compgen -G ".device/$1"; compgen -G ".device-p[0-9]*/$1"; compgen -G ".device-joined/$1"; true; }
# detached LOG CMD...: CMD in its own process session (setsid), so it runs on between calls while the machine is
# held, with the MetaWorld kernels carried here, unbuffered output and JAX's compile log (the profile's source).
detached() {
  local log=$1; shift
  WARP_CACHE_PATH=$PWD/.device-warp PYTHONUNBUFFERED=1 JAX_LOG_COMPILES=1 setsid nohup "$@" > "$log" 2>&1 < /dev/null &
}
# Cuts core.tar.xz and extra.tar.xz (in STAGE) into parts that each fit one call beside the working tree (a call
# carries at most 64 MiB with it; 4 MiB are left for the tree to grow) and spreads them over .device-p0,
# .device-p1, ... (largest first, each into the first folder with room); .device/parts.sha256 checks the joins.
# CALL_BYTES and TREE_BYTES replace the limit and the tree's measured size (the tests use them).
# Files `slim` left out of the checkout are listed by git but absent, and not carried: stat skips them.
tree_bytes() {
  echo "${TREE_BYTES:-$( (git ls-files -z; git ls-files -z --others --exclude-standard) | xargs -0 stat -c %s 2> /dev/null | awk '{s += $1} END {print s}')}"
}
# What one call may carry beside the working tree, in bytes (refused when nothing is left).
call_room() {
  local tree budget
  tree=$(tree_bytes)
  budget=$(( ${CALL_BYTES:-$(( 60 * 1048576 ))} - tree ))
  [ "$budget" -gt 0 ] || { echo "the working tree ($tree bytes) leaves no room for a part in a call" >&2; return 1; }
  echo "$budget"
}
folder_bytes() { find "$1" -type f -printf '%s\n' | awk '{s += $1} END {print s + 0}'; }
place_parts() {
  local stage=$1 budget part size placed i
  budget=$(call_room) || return 1
  # The checksums of pieces `fit` cut (any archive but these two) are kept.
  local kept
  kept=$(grep -v ' core.tar.xz$\| extra.tar.xz$' .device/parts.sha256 2>/dev/null || true)
  mkdir -p .device && (cd "$stage" && sha256sum core.tar.xz extra.tar.xz) > .device/parts.sha256
  [ -z "$kept" ] || echo "$kept" >> .device/parts.sha256
  rm -f "$stage"/xzpart* "$stage"/extrapart*
  split -b "$budget" -d "$stage/core.tar.xz" "$stage/xzpart"
  split -b "$budget" -d "$stage/extra.tar.xz" "$stage/extrapart"
  # Files `fit` moved out of .device go back there before the part folders are made anew (a newer file of the
  # same name already in .device wins).
  if compgen -G '.device-p[0-9]*' > /dev/null; then
    find .device-p[0-9]* -maxdepth 1 -type f ! -name 'xzpart*' ! -name 'extrapart*' -exec mv -n -t .device {} +
  fi
  rm -rf .device-p[0-9]*
  # Pieces of a file `fit` cut are joined back into it (fit cuts it anew for the tree as it is now).
  local name
  for name in $(awk '$2 != "core.tar.xz" && $2 != "extra.tar.xz" {print $2}' .device/parts.sha256); do
    compgen -G ".device/$name.part*" > /dev/null || continue
    # A whole copy already in .device is the newer one; pieces that do not match their checksum stay, named.
    if [ ! -e ".device/$name" ] && ! join_parts "$name" "$name.part" ".device/$name"; then
      rm -f ".device/$name"
      exit 1
    fi
    rm -f ".device/$name".part*
    sed -i "/  $name\$/d" .device/parts.sha256
  done
  local -a room=()
  while read -r size part; do
    placed=
    for i in "${!room[@]}"; do
      if [ "${room[$i]}" -ge "$size" ]; then placed=$i; break; fi
    done
    if [ -z "$placed" ]; then placed=${#room[@]}; room+=("$budget"); mkdir -p ".device-p$placed"; fi
    room[placed]=$(( room[placed] - size ))
    mv "$part" ".device-p$placed/"
  done < <(stat -c '%s %n' "$stage"/xzpart* "$stage"/extrapart* | sort -rn)
  echo "parts of at most $budget bytes (the working tree is $(tree_bytes)) in ${#room[@]} folders, one call each:"
  ls -la .device-p*
}
# Whether a policy checkpoint keeps its optimised parameters beside the moving average (`params/online.NAME`,
# training/src/policy_ema.rs), from the header.
holds_online_parameters() { header_says "$1" 'any(k.startswith("params/online.") for k in h)'; }
# Whether a checkpoint's stage finished (its metadata's `done`, training/src/pretrain.rs), from the header.
checkpoint_done() { header_says "$1" 'h.get("__metadata__", {}).get("done") == "true"'; }
# header_says FILE EXPR: whether the Python expression EXPR holds of a safetensors file's header `h` (a dict of
# tensor names and `__metadata__`), read alone: 8 bytes of length, then JSON.
header_says() {
  python3 -c 'import json, struct, sys
f = open(sys.argv[1], "rb"); n = struct.unpack("<Q", f.read(8))[0]; h = json.loads(f.read(n))
sys.exit(0 if eval(sys.argv[2]) else 1)' "$1" "$2"
}
# The pieces of an earlier cut of NAME (`fit`), in .device or a part folder, their checksum line, and a whole
# earlier copy moved into a part folder: the new whole copy in .device replaces them all.
forget_pieces() {
  sed -i "/  $1\$/d" .device/parts.sha256 2>/dev/null || true
  find .device .device-p[0-9]* -maxdepth 1 -name "$1.part*" -delete 2>/dev/null || true
  find .device-p[0-9]* -maxdepth 1 -name "$1" -delete 2>/dev/null || true
}
# Joins one archive's parts (PREFIX00, PREFIX01, ... in whichever .device-p* folders they came) into OUT and
# checks it against the checksum pack wrote, so a missing or stale part is named instead of failing in tar.
join_parts() {
  local name=$1 prefix=$2 out=$3 want
  find .device .device-p* -name "$prefix*" -printf '%f %p\n' 2>/dev/null | sort | cut -d' ' -f2 | xargs -r cat > "$out"
  # NAME is the archive's name without .tar.xz (core, extra) or a file's whole name (what fit cut).
  want=$(awk -v n="$name" '$2 == n || $2 == n ".tar.xz" {print $1}' .device/parts.sha256 2>/dev/null | head -1)
  [ -n "$want" ] || { echo "no checksum of $name(.tar.xz) in .device/parts.sha256 (run pack)" >&2; return 1; }
  [ "$(sha256sum < "$out" | cut -d' ' -f1)" = "$want" ] && return 0
  echo "the $name archive's parts ($(find .device-p* -name "$prefix*" -printf '%f ' 2>/dev/null)) do not match" \
    ".device/parts.sha256: carry every .device-p* folder of one pack" >&2
  return 1
}
# A protocol's state an earlier machine returned (`protocol-return`, joined here by `protocol-carry` into
# .device/resume-WHAT.tar.xz, cut by `fit` where larger than a call): unpacked into the runs folder, where
# `protocol-start` resumes the pretraining and reuses the demos.
unpack_resume() {
  local runs=${RUNS:-$PWD/.device-runs} r
  for r in $(device_files 'resume-*.tar.xz'); do
    # A file the runs folder holds newer (a run here went on past the carried state) is kept.
    mkdir -p "$runs" && tar -C "$runs" --keep-newer-files -xJf "$r" 2> /tmp/resume-unpack.txt \
      || { echo "unpacking $r into $runs failed: $(tail -3 /tmp/resume-unpack.txt)" >&2; return 1; }
    echo "protocol state from $r into $runs: $(tar -tJf "$r" | grep -c -v '/$') files"
  done
}
# Warp's per-module load lines and MuJoCo-Warp's solver-iteration warnings, left out of the logs shown.
WARP_NOISE='^Module \|solver iterations\|To disable'
case $what in
  pack)
    set -e
    stage=${STAGE:-/tmp/afro-gpu-stage}
    rm -rf "$stage" && mkdir -p "$stage/wheels" "$stage/site"
    lock=python/requirements.lock
    pins=$(grep -iE '^(mujoco|mujoco-mjx|warp-lang|brax|metaworld|gymnasium|farama-notifications|cloudpickle|trimesh|etils|jaxopt|tensorboardx|glfw|pyopengl|imageio|mcap|mcap-protobuf-support|zstandard|lz4|protobuf|ml_collections)==' "$lock")
    # shellcheck disable=SC2086
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      --platform any -d "$stage/wheels" $pins
    for w in "$stage"/wheels/*.whl; do python3 -m zipfile -e "$w" "$stage/site"; done
    # Examples, tests and the studio web client are not needed to simulate or render.
    rm -rf "$stage/site/warp/examples" "$stage/site/warp/tests" "$stage/site/mujoco/mjx/test_data" \
      "$stage/site/mujoco/experimental/studio/web"
    # Two archives: the core (all the Adroit experts need: MuJoCo, MJX, Warp's CUDA library, brax) and the rest
    # (Warp's CPU compiler, metaworld, MuJoCo's studio), which only the MetaWorld jobs need.
    (
      cd "$stage"
      extra=(site/warp/bin/warp-clang.so site/mujoco/experimental site/metaworld site/metaworld-*.dist-info)
      tar -cf - "${extra[@]/#/--exclude=}" site | xz -7 -T2 > core.tar.xz
      tar -cf - "${extra[@]}" | xz -7 -T2 > extra.tar.xz
    )
    place_parts "$stage"
    # The Adroit scenes: gymnasium-robotics' asset files only (afro_envs finds the package without importing it).
    py="$(env -u AFRO_HOME target/debug/afro env-path)/bin/python"  # the project's venv (not the device's home)
    gr=$("$py" -c "import importlib.util as u; print(u.find_spec('gymnasium_robotics').submodule_search_locations[0])")
    tar -C "$(dirname "$gr")" -cf - gymnasium_robotics/__init__.py gymnasium_robotics/envs/assets/adroit_hand \
      | xz -6 -T2 > .device/adroit-assets.tar.xz
    ls -la .device/adroit-assets.tar.xz
    # Warp's CUDA kernels of both Adroit tasks, compiled here for sm_90 (scripts/warp_aot.py): a fresh machine
    # otherwise spends ~200 s compiling them. CUBIN and metadata only (sources and link inputs stay here).
    for task in adroit-door adroit-pen; do
      WARP_CACHE_PATH="$stage/aot/warp-$task" PYTHONPATH=mjx_envs/python "$py" scripts/warp_aot.py "$task" 2>&1 \
        | grep -v "$WARP_NOISE" | tail -2
    done
    for cache in "$stage"/aot/*/; do trim_kernel_cache "$cache"; done
    tar -C "$stage/aot" -cf - warp-adroit-door warp-adroit-pen | xz -9 -T2 > .device/warp-cache.tar.xz
    ls -la .device/warp-cache.tar.xz
    # The same for the MetaWorld tasks (physics and point-cloud renderer at the demos' and evaluation's batch
    # sizes) into one cache: most modules are shared, so the 14 tasks take ~20 MB (1.3 MB compressed).
    mapfile -t mw < <(sed -n '/^tasks = \[/,/^\]/p' configs/paper.toml | grep -o '"[a-z-]*"' | tr -d '"')
    WARP_CACHE_PATH="$stage/aot-mw" PYTHONPATH=mjx_envs/python "$py" scripts/warp_aot.py "${mw[@]}" \
      --batches 25,50 --points 512 2>&1 | grep -v "$WARP_NOISE" | tail -1
    # The reference's scene (docs/results/variants-reference-scene.txt's tasks) builds other kernels.
    WARP_CACHE_PATH="$stage/aot-mw" PYTHONPATH=mjx_envs/python "$py" scripts/warp_aot.py dial-turn coffee-pull \
      push-wall peg-insert-side --batches 25,50 --points 512 --no-retaining-wall --render-sites 2>&1 \
      | grep -v "$WARP_NOISE" | tail -1
    trim_kernel_cache "$stage/aot-mw"
    tar -C "$stage/aot-mw" -cf - . | xz -9 -T2 > .device/warp-mw-all.tar.xz
    ls -la .device/warp-mw-all.tar.xz
    ;;
  slim)
    # Here: docs/ (57 MB of filed results) leaves the checkout through git's sparse checkout, all but
    # docs/results/ (the campaign reads it) and docs/experts/ (the Adroit experts the demos and resumes use), so a
    # call carries the working tree in ~22 MB and a part folder the rest; `repart` and `fit` after it cut fewer,
    # larger parts. Nothing is lost: `full` brings docs/ back from git; run it before anything files into the
    # rest of docs/ (gpu-variants.sh, laptop-results.sh, measure-table.py).
    git sparse-checkout set --no-cone '/*' '!/docs/*' '/docs/results/' '/docs/experts/'
    echo "docs/ left out but docs/results/ and docs/experts/: the working tree is $(tree_bytes) bytes (\`device-gpu.sh full\` restores it)"
    ;;
  full)
    git sparse-checkout disable
    echo "the whole checkout is back: the working tree is $(tree_bytes) bytes"
    ;;
  expert-carry)
    # Here: `expert-carry DIR [NAME]` packs an expert run filed under docs/experts/ (expert.safetensors,
    # config.toml, curve.jsonl) as the TASK.tar experts-wait returns, into .device/experts/ (or
    # .device/experts-NAME/, for EX=.device-experts-NAME), so a fresh checkout's next machine resumes it.
    set -e
    dir=${2:?usage: device-gpu.sh expert-carry DIR [NAME]}
    case ${3:-} in
      *[!a-z0-9-]*) echo "NAME '$3': letters, digits and '-' only (it names .device/experts-NAME/)" >&2; exit 1 ;;
    esac
    for f in expert.safetensors config.toml curve.jsonl; do
      [ -f "$dir/$f" ] || { echo "$dir has no $f: not an expert run (experts-wait's TASK.tar holds all three)" >&2; exit 1; }
    done
    task=$(sed -n 's/^task = "\(.*\)"$/\1/p' "$dir/config.toml")
    [ -n "$task" ] || { echo "$dir/config.toml names no task" >&2; exit 1; }
    dest=.device/experts${3:+-$3}
    stage=$(mktemp -d)
    trap 'rm -rf "$stage"' EXIT
    mkdir -p "$stage/$task" "$dest"
    cp "$dir"/expert.safetensors "$dir"/config.toml "$dir"/curve.jsonl "$stage/$task/"
    tar -C "$stage" -cf "$dest/$task.tar" "$task"
    echo "$dest/$task.tar: $task from $dir, resumed by the next machine's setup and experts-start"
    ;;
  receive)
    ls -la .device-p* 2>&1
    ;;
  fit)
    # Here, before carrying: while .device (the afro wheel, the kernel and XLA caches) would not fit one call
    # beside the working tree, its largest file moves into the first part folder with room (a new one where
    # none has); setup finds each where it is. Prints the folders to carry, each in its own call.
    set -e
    budget=$(call_room)
    while [ "$(folder_bytes .device)" -gt "$budget" ]; do
      line=$(find .device -maxdepth 1 -type f ! -name parts.sha256 -printf '%s %p\n' | sort -rn | head -1)
      [ -n "$line" ] || { echo "what fit leaves in .device (parts.sha256, experts/: $(folder_bytes .device) bytes) is over a call's room ($budget bytes)" >&2; exit 1; }
      size=${line%% *} file=${line#* }
      base=$(basename "$file")
      # The pieces of this loop's own cuts move on as they are (one larger than a call is an earlier cut's);
      # of a whole file, an earlier copy of its name (whole in a part folder, or cut) would reach setup beside it.
      case $base in
        *.part[0-9]*)
          [ "$size" -gt "$budget" ] && { echo "$base is a piece of an earlier cut: run repart first" >&2; exit 1; } ;;
        *) forget_pieces "$base" ;;
      esac
      if [ "$size" -gt "$budget" ]; then
        # Larger than a call (an XLA cache, the wheel): cut in pieces, its checksum beside the parts' so setup
        # checks the join.
        (cd .device && sha256sum "$base") >> .device/parts.sha256
        split -b "$budget" -d "$file" "$file.part" && rm "$file"
        echo "cut $base ($size bytes) in pieces of $budget"
        continue
      fi
      dest=
      for d in $(ls -d .device-p[0-9]* 2>/dev/null | sort -V); do
        [ $(( $(folder_bytes "$d") + size )) -le "$budget" ] && { dest=$d; break; }
      done
      if [ -z "$dest" ]; then
        n=0; while [ -e ".device-p$n" ]; do n=$((n + 1)); done
        dest=.device-p$n && mkdir "$dest"
      fi
      mv "$file" "$dest/" && echo "moved $(basename "$file") ($size bytes) into $dest"
    done
    echo "carry, one call each: $(ls -d .device-p[0-9]* 2>/dev/null | sort -V | tr '\n' ' ')then .device ($(folder_bytes .device) bytes; $budget fit beside the tree)"
    ;;
  repart)  # the archives of the last pack, cut anew for the working tree as it is now (no download)
    set -e
    stage=${STAGE:-/tmp/afro-gpu-stage}
    mkdir -p "$stage"
    join_parts core xzpart "$stage/core.tar.xz" && join_parts extra extrapart "$stage/extra.tar.xz"
    place_parts "$stage"
    ;;
  join)  # join NAME PREFIX OUT: what setup does with each archive's parts, on its own
    join_parts "$2" "$3" "$4"
    ;;
  trim)  # trim DIR: a Warp kernel cache cut to what a GPU loads, as pack does
    trim_kernel_cache "$2"
    ;;
  setup)
    set -e
    join_parts core xzpart /tmp/core.tar.xz || exit 1
    rm -rf "$SITE" /tmp/unpack && mkdir -p "$SITE"
    unpack() { python3 -c "import tarfile, sys; tarfile.open(sys.argv[1]).extractall(sys.argv[2], filter='fully_trusted')" "$1" /tmp/unpack; }
    unpack /tmp/core.tar.xz
    # The MetaWorld archive (Warp's CPU compiler, metaworld) is optional: the Adroit experts run without it.
    if join_parts extra extrapart /tmp/extra.tar.xz 2> /tmp/extra-join.txt; then
      unpack /tmp/extra.tar.xz
    else
      echo "no complete MetaWorld archive: Adroit only ($(cat /tmp/extra-join.txt))"
    fi
    cp -r /tmp/unpack/site/. "$SITE/"
    # Files `fit` cut in pieces (an XLA cache larger than a call), joined and checked into .device-joined/.
    rm -rf .device-joined && mkdir -p .device-joined
    { grep -v ' core.tar.xz$\| extra.tar.xz$' .device/parts.sha256 || true; } | while read -r _ name; do
      # A whole copy carried beside old pieces is the newer one.
      [ -n "$(device_files "$name")" ] && continue
      join_parts "$name" "$name.part" ".device-joined/$name" || rm -f ".device-joined/$name"
    done
    wheel=$(device_files 'afro-*.whl' | head -1)
    [ -n "$wheel" ] || { echo "no afro wheel in .device or a part folder (maturin build, then fit)" >&2; exit 1; }
    python3 -m pip install -q --no-deps --no-index --target "$SITE" --upgrade "$wheel"
    # Caches an earlier machine returned (`CACHES=1 ... experts-wait` or `protocol-wait`): Warp's kernels (sm_90,
    # for H100 and H200) and XLA's executables (used only where the device kind matches, so one archive per kind
    # may be carried, e.g. jax-cache-h100.tar.xz beside jax-cache-h200.tar.xz: their keys differ) save most of
    # the first compiles.
    for c in $(device_files warp-cache.tar.xz); do mkdir -p .device-experts && tar -C .device-experts -xJf "$c"; done
    for c in $(device_files 'jax-cache*.tar.xz'); do mkdir -p .device-home && tar -C .device-home -xJf "$c"; done
    # Warp's kernels of the MetaWorld tasks (pack's warp-mw-all) and those a protocol compiled on an earlier
    # machine (protocol-wait's warp-protocol.tar.xz: the Adroit renderer's), where the protocol's processes look.
    for c in $(device_files 'warp-mw-*.tar.xz') $(device_files 'warp-protocol-*.tar.xz'); do
      mkdir -p .device-warp && tar -C .device-warp -xJf "$c"
    done
    for c in $(device_files adroit-assets.tar.xz); do tar -C "$SITE" -xJf "$c"; done
    # Expert runs an earlier machine returned (experts-wait's TASK.tar, put in .device/experts/, or in
    # .device/experts-NAME/ for the runs of EX=.device-experts-NAME): experts-start then resumes them, so
    # training time adds up over device sessions.
    for t in .device/experts*/*.tar; do
      [ -f "$t" ] || continue
      into=.device-$(basename "$(dirname "$t")")
      mkdir -p "$into" && tar -C "$into" -xf "$t" && echo "resuming from $t (into $into)"
    done
    unpack_resume
    # brax's PPO imports ml_collections, which the device's Python lacks: pack puts it in the core archive since
    # 2026-12-25; a wheel carried in .device (an older pack's parts) is installed here.
    for w in $(device_files 'ml_collections-*.whl'); do python3 -m pip install -q --no-deps --no-index --target "$SITE" "$w"; done
    python3 -c "import yaml" 2>/dev/null || python3 -m pip install -q --no-deps --no-index --target "$SITE" $(device_files '[Pp][Yy][Yy][Aa][Mm][Ll]-*.whl')
    python3 -c "import brax.training.agents.ppo.train" 2> /dev/null && echo "brax ppo: ok" \
      || echo "brax's PPO does not import here: the Adroit experts cannot train (the MetaWorld jobs can)" >&2
    nvidia-smi --query-gpu=name,memory.total --format=csv
    python3 -c "import mujoco, mujoco.mjx, warp, brax; warp.init(); print('mujoco', mujoco.__version__, 'warp', \
      warp.__version__, 'cuda:', warp.is_cuda_available(), 'cpu (needs the MetaWorld archive):', warp.is_cpu_available())"
    python3 -m afro doctor 2>&1 | tail -20
    ;;
  bench-eval)
    # bench-eval [afro bench eval ARGS]: where one evaluation batch's time goes (default: the door under
    # configs/adroit.toml), with the carried XLA and Warp caches.
    nvidia-smi --query-gpu=name,memory.total --format=csv
    WARP_CACHE_PATH=$PWD/.device-warp python3 -m afro bench eval "${@:2}" 2>&1 | grep -v "$WARP_NOISE" \
      | tee "$OUT/bench-eval-gpu.txt"
    ;;
  bench)
    {
      nvidia-smi --query-gpu=name,memory.total --format=csv
      python3 -m afro bench envs --task push --batches "${BATCHES:-1,64,512,2048,8192}" --steps 20
    } 2>&1 | tee "$OUT/bench-envs-gpu.txt"
    ;;
  parallel)
    # Data parallelism on every GPU of the machine (an nvidia-h100-x8 kind for 1, 2, 4, 8): train-step
    # scaling, then sharded rollouts with point clouds against one device (GPUs get a render context each).
    {
      nvidia-smi --query-gpu=name,memory.total --format=csv
      python3 -m afro bench parallel --devices 1,2,4,8 --scaling weak
      python3 -m afro bench parallel --devices 1,2,4,8 --scaling strong
      python3 -m afro bench parallel --devices 1,2,4,8 --case policy --scaling weak --iters 5
      python3 - "$PWD/mjx_envs/python" <<'PY'
import sys, time
sys.path.insert(0, sys.argv[1])
import jax, numpy as np
from jax.sharding import Mesh
from afro_loops.rollout import ExpertCollector
n = jax.device_count()
mesh = Mesh(np.asarray(jax.devices()), ("data",))
t = time.time(); one = ExpertCollector("push", batch=8 * n, points=512, steps=20).collect(0, 0); t1 = time.time() - t
t = time.time(); many = ExpertCollector("push", batch=8 * n, points=512, steps=20, mesh=mesh).collect(0, 0); tn = time.time() - t
print(f"sharded rollout on {n} GPUs (incl. compile): {tn:.1f} s, one GPU {t1:.1f} s")
for k in one:
    print(k, "equal" if np.array_equal(one[k], many[k]) else f"max diff {np.abs(one[k] - many[k]).max()}")
PY
    } 2>&1 | tee "$OUT/parallel-gpu.txt"
    ;;
  realworld)
    # Point Transformer AFRO pretraining on an ingested recording (needs only the afro wheel and the host's JAX:
    # carry .device with the wheel and blocks.mcap, made by `afro ingest depth`).
    wheel=$(device_files 'afro-*.whl' | head -1)
    [ -n "$wheel" ] || { echo "no afro wheel in .device or a part folder (maturin build, then fit)" >&2; exit 1; }
    python3 -m pip install -q --no-deps --no-index --target "$SITE" --upgrade "$wheel"
    recording=$(device_files blocks.mcap | head -1)
    [ -n "$recording" ] || { echo "no whole blocks.mcap in .device or a part folder (afro ingest depth; realworld joins no pieces)" >&2; exit 1; }
    {
      nvidia-smi --query-gpu=name,memory.total --format=csv
      python3 -m afro bench models --encoder pointnet --points 1024 --windows 32 --pairs 8 --iters 10
      python3 -m afro bench models --encoder point-transformer --points 1024 --windows 32 --pairs 8 --iters 10
      python3 -m afro run configs/real-world.toml --quiet -s datasets.recording=\"$PWD/$recording\" \
        -s out=\"$PWD/.device-runs\" -s pretrain.epochs="${EPOCHS:-3}" -s pretrain.batch=32
      tail -n 3 .device-runs/recording/pretrain-afro/seed0/metrics.jsonl
    } 2>&1 | tee "$OUT/realworld-gpu.txt"
    ;;
  protocol)
    task=${2:-dial-turn}
    {
      nvidia-smi --query-gpu=name,memory.total --format=csv
      python3 -m afro run configs/paper.toml --quiet -s "tasks=[\"$task\"]" -s out=\"$PWD/.device-runs\" "${@:3}"
    } 2>&1 | tee -a "$OUT/protocol-$task.txt"
    archive_results .device-runs
    ;;
  protocol-start)
    # One task's whole protocol in the background (setsid), so it runs on between calls while the machine is
    # held: DP3 (`afro run` with methods = ["dp3"], which makes the demos first) and, side by side on the same
    # GPU once the demos exist, each pretrained-encoder method's pretraining, then its policy (PRETRAINED, default
    # "afro"); then `afro run` over all, which finds every stage done and writes the report. The processes share
    # the card's memory evenly. JAX logs each compile (the profile splits compile from run). Follow with
    # `protocol-wait SECONDS` calls.
    task=${2:-next}
    if [ "$task" = next ]; then
      # The campaign: the first task of the paper's order (configs/paper.toml) with no results committed yet and
      # no protocol started on this machine (.device-claimed), so each `protocol-start next` takes its own task.
      task=$(scripts/campaign-next.sh docs/results configs/paper.toml .device-claimed)
      [ -n "$task" ] || { echo "every task of configs/paper.toml has results in docs/results/ or was started here"; exit 0; }
    fi
    echo "$task" >> .device-claimed
    echo "protocol: $task"
    runs=${RUNS:-$PWD/.device-runs}
    mkdir -p "$runs"
    nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$runs/gpu.txt"
    { echo "PRETRAINED=${PRETRAINED:-afro} DP3=${DP3:-1} PRETRAIN_SECONDS=${PRETRAIN_SECONDS:-}"; printf '%s\n' "${@:3}"; } \
      > "$runs/extra-args.txt"
    # PRETRAINED (default "afro") names the methods run beside DP3, e.g. "afro dynamo3d point-mae pointdif".
    detached "$runs/protocol.log" scripts/device-protocol.sh "$task" "$runs" "${@:3}"
    sleep "${WAIT:-20}"
    tail -n 5 "$runs/protocol.log"
    ;;
  variants-start)
    # variants-start TASK FILE: one `afro run` of TASK (configs/paper.toml, DP3 unless the line sets `methods`)
    # per line of FILE ("NAME -s KEY=VALUE ..."), each in its own process session under $RUNS/NAME, side by side
    # on the GPU (memory on demand). Follow with `protocol-wait SECONDS` (it waits for these too); file with
    # scripts/gpu-variants.sh.
    task=$2 runs=${RUNS:-$PWD/.device-runs-variants}
    mkdir -p "$runs"
    nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$runs/gpu.txt"
    cp "$3" "$runs/variants.txt"
    while read -r name args; do
      eval "sets=($args)"
      mkdir -p "$runs/$name"
      XLA_PYTHON_CLIENT_PREALLOCATE=false detached "$runs/$name.log" python3 -m afro run "${CONFIG:-configs/paper.toml}" \
        --quiet -s "tasks=[\"$task\"]" -s 'methods=["dp3"]' -s "out=\"$runs/$name\"" "${sets[@]}"
      echo "started $name (pid $!): ${sets[*]}"
    done < <(variant_lines "$3")
    # PAIR=ema|ddim|starts: once these variants end, a paired comparison on each one's last policy checkpoint
    # (scripts/compare-samplers.sh, EPISODES each, into $RUNS/average.md, samplers.md or starts.md), so a single held machine
    # gives both the runs and their comparison; protocol-wait waits for it too.
    if [ -n "${PAIR:-}" ]; then
      PAIR=$PAIR detached "$runs/pair.log" bash "$0" pair-after "$runs" "$runs/variants.txt"
      echo "started the $PAIR comparison after them (pid $!)"
    fi
    ;;
  pair-after)
    # pair-after RUNS FILE (variants-start's PAIR): waits for the variants of FILE under RUNS, then compares. With
    # PAIR=ema only the checkpoints that keep the optimised parameters beside their average (a run with the average
    # on, however its config said so) have two sets to compare.
    runs=$2
    while pgrep -f "[a]fro run .*out=\"$runs/" > /dev/null; do sleep 5; done
    cks=()
    while read -r name _; do
      for ck in "$runs/$name"/*/*/seed*/policy/last.safetensors; do
        [ -f "$ck" ] || continue
        [ "$PAIR" = ema ] && ! holds_online_parameters "$ck" && continue
        cks+=("$ck")
      done
    done < <(variant_lines "$3")
    [ ${#cks[@]} -gt 0 ] || { echo "no policy checkpoint to compare under $runs"; exit 1; }
    AFRO="python3 -m afro" EPISODES=${EPISODES:-200} "$(dirname "$0")/compare-samplers.sh" "$runs" "${cks[@]}"
    ;;
  stop)
    # stop METHOD...: ends the named methods' pretraining or policy processes of the protocol in RUNS (e.g. one
    # that cannot finish in the time left); the protocol goes on with the others and reports those that
    # finished. Another runs folder's processes are left alone (their `-s out="..."` differs). The bracket in
    # the pattern keeps pgrep from matching this command's own shell.
    runs=${RUNS:-$PWD/.device-runs}
    out=$(printf 'out="%s"' "$runs" | sed 's/[][\.*^$+?(){}|]/\\&/g')
    for m in "${@:2}"; do
      # DP3's is the protocol's `afro run` over DP3 alone (`methods` last: not a variant's); a pretrained
      # method's, its pretraining or policy.
      if [ "$m" = dp3 ]; then
        pids=$(pgrep -f "[a]fro run .*$out.*methods=\\[\"dp3\"\\]\$" || true)
      else
        pids=$(pgrep -f "[a]fro (pretrain|train-policy) .*$out.*--method $m( |\$)" || true)
      fi
      if [ -n "$pids" ]; then kill $pids && echo "stopped $m ($pids)"; else echo "no $m process"; fi
    done
    ;;
  protocol-wait)
    # Waits up to $2 seconds (or until the protocol is done), then returns its logs and result files.
    runs=${RUNS:-$PWD/.device-runs}
    end=$(( $(date +%s) + ${2:-500} ))
    while [ "$(date +%s)" -lt "$end" ] && pgrep -f '[d]evice-protocol.sh|[a]fro run|[p]air-after' > /dev/null; do sleep 5; done
    pgrep -fa "afro " | cut -c1-160 || echo "no afro process left"
    command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
    for log in "$runs"/*.log; do
      echo "== $(basename "$log")"
      # Compiles of a second or more, and the stage lines (Warp's module loads left out).
      grep -v "$WARP_NOISE" "$log" | grep -v 'Finished tracing\|Compiling \|in 0\.[0-9]* sec' | tail -n 40
    done
    archive_results "$runs"
    if [ "${CACHES:-0}" = 1 ]; then
      # XLA's executables and Warp's kernels, for a later machine of the same kind to start warm.
      return_archive jax-cache.tar.xz -C "$PWD/.device-home" jax-cache
      # Laid out as pack's warp-mw-all (relative to .device-warp): carried here as
      # .device/warp-protocol-NAME.tar.xz (after `trim` of its unpacked copy), setup unpacks it where it came from.
      return_archive warp-protocol.tar.xz -C "$PWD/.device-warp" .
    fi
    ls -la "$OUT"
    ;;
  protocol-return)
    # protocol-return demos|pretrain [METHOD]: what the next machine needs to go on with a protocol this lease
    # cannot finish (PRETRAIN_SECONDS, device-protocol.sh), from RUNS: the demos (demos/*.mcap and their record),
    # or each pretraining's folder (METHOD's only if named) with its last.safetensors, logs and metrics (not
    # best.safetensors, not the exported encoder). $OUT/resume-WHAT.tar.xz in pieces of 15 MiB (PIECE_BYTES: the
    # tests') and its checksum; one call's files come back up to 64 MiB, so the demos and the pretraining go in
    # calls of their own. Here: `protocol-carry FILES_AT...` then `fit`.
    # METHOD names the pretraining as its folder does (afro, dynamo3d, point_mae; point-mae is taken too).
    runs=${RUNS:-$PWD/.device-runs} what=${2:-} method=${3:-*}
    method=${method//-/_}
    case $what in
      demos) files=$(cd "$runs" && find demos -maxdepth 1 -type f \( -name '*.mcap' -o -name '*.json' \) 2>/dev/null) ;;
      pretrain) files=$(cd "$runs" && find . -mindepth 3 -maxdepth 3 -type d -path "./*/pretrain-$method/seed*" \
        -exec find {} -maxdepth 1 -type f ! -name best.safetensors ! -name encoder.safetensors ! -name '*.partial' \; 2>/dev/null) ;;
      *) echo "usage: device-gpu.sh protocol-return demos|pretrain [METHOD]" >&2; exit 2 ;;
    esac
    [ -n "$files" ] || { echo "nothing to return for '$what' under $runs" >&2; exit 1; }
    # A checkpoint being replaced while this reads it is read whole: the write goes to a .partial file first.
    # xz on every core: the logs shrink tenfold, the floats a little (a pretraining's 64 MB checkpoint and its
    # per-step log came to more than a call returns as they are).
    echo "$files" | tar -C "$runs" -cf - -T - | xz -1 -T0 > "$OUT/resume-$what.tar.xz" \
      || { rm -f "$OUT/resume-$what.tar.xz"; echo "packing $what under $runs failed" >&2; exit 1; }
    size=$(stat -c %s "$OUT/resume-$what.tar.xz")
    if [ "$size" -gt $(( 63 * 1048576 )) ]; then
      rm -f "$OUT/resume-$what.tar.xz"
      echo "resume-$what.tar.xz would be $size bytes, over what one call returns (64 MiB): name one METHOD, or" \
        "return from a RUNS folder of one task" >&2; exit 1
    fi
    (cd "$OUT" && sha256sum "resume-$what.tar.xz" > "resume-$what.tar.xz.sha256" \
      && split -b "${PIECE_BYTES:-$(( 15 * 1048576 ))}" -d "resume-$what.tar.xz" "resume-$what.tar.xz.part" \
      && rm "resume-$what.tar.xz") || { echo "cutting resume-$what.tar.xz failed" >&2; exit 1; }
    echo "resume-$what.tar.xz: $size bytes in $(ls "$OUT"/resume-"$what".tar.xz.part* | wc -l) pieces:"
    echo "$files" | sed 's/^/  /'
    ;;
  protocol-carry)
    # Here: protocol-carry FILES_AT...: the pieces protocol-return sent back (each call's files folder) joined
    # and checked into .device/resume-WHAT.tar.xz (a later return of the same WHAT replaces it), for the next
    # machine's setup to unpack into its runs folder. Then `fit`.
    set -e
    [ $# -ge 2 ] || { echo "usage: device-gpu.sh protocol-carry FILES_AT..." >&2; exit 2; }
    mkdir -p .device
    for d in "${@:2}"; do
      found=
      for sum in "$d"/resume-*.tar.xz.sha256; do
        [ -f "$sum" ] || continue
        found=1 name=$(basename "$sum" .sha256)
        cat "$d/$name".part* > ".device/$name.joining"
        want=$(cut -d' ' -f1 "$sum")
        if [ "$(sha256sum < ".device/$name.joining" | cut -d' ' -f1)" != "$want" ]; then
          rm -f ".device/$name.joining"
          echo "$d: the pieces of $name ($(cd "$d" && ls "$name".part* | tr '\n' ' ')) do not match its checksum" >&2
          exit 1
        fi
        # It replaces an earlier carry of the same name, whole (`fit` may have moved it into a part folder) or
        # in pieces: setup would unpack every copy it finds.
        forget_pieces "$name"
        mv ".device/$name.joining" ".device/$name"
        echo ".device/$name: $(tar -tJf ".device/$name" | grep -c -v '/$') files from $d"
      done
      [ -n "$found" ] || { echo "$d holds no resume-*.tar.xz.sha256 (protocol-return's files)" >&2; exit 1; }
    done
    echo "then: scripts/device-gpu.sh fit"
    ;;
  resume)  # what setup does with the carried protocol state (resume-*.tar.xz), on its own
    unpack_resume
    ;;
  expert)
    # PPO expert of an Adroit task for at most BUDGET seconds (the parameters are saved after every PPO
    # evaluation, so the time limit loses at most the steps since the last one), then its 100-episode
    # evaluation and, if it is good enough, the 100 demos. Outputs (no MCAP: too large to return) under $OUT.
    task=${2:-adroit-door}
    ex=$PWD/.device-experts
    {
      nvidia-smi --query-gpu=name,memory.total --format=csv
      resume=(); [ -f "$ex/$task/expert.safetensors" ] && resume=(--resume)
      timeout -s INT $(( ${BUDGET:-420} + 150 )) python3 -m afro expert train --task "$task" --quiet --no-eval \
        --max-seconds "${BUDGET:-420}" "${resume[@]}" \
        -s out=\"$ex\" "${@:3}"
      echo "train exit $?"
      python3 -m afro expert eval --task "$task" --expert "$ex/$task/expert.safetensors" -s out=\"$ex\"
      if [ -n "${DEMOS:-}" ] && grep -q "\"success\": [1-9]\|\"success\": 0\.[1-9]" "$ex/$task/eval.json"; then
        python3 -m afro demos --task "$task" --expert "$ex/$task/expert.safetensors" --episodes 100 --batch 100 --max-tries-per-episode 2 \
          --out "$PWD/.device-demos" && python3 -m afro data inspect "$PWD/.device-demos/$task.mcap" | head -20
      fi
    } 2>&1 | tee -a "$OUT/expert-$task.txt"
    mkdir -p "$OUT/$task" && cp "$ex/$task"/*.{safetensors,jsonl,png,svg,json,md,toml} "$OUT/$task/" 2>/dev/null
    ;;
  experts-start)
    # Several Adroit experts at once on the one GPU, each in its own process session (setsid), so they run on
    # between calls while the machine is held: train for at most BUDGET seconds (saved at every PPO evaluation),
    # then the 100-episode evaluation (NO_EVAL=1 leaves it out: `afro expert eval` also runs on a CPU). JAX
    # allocates on demand so the processes share the card.
    # Follow with `experts-wait SECONDS` calls (each within 30 s of the last, or the machine goes back).
    # EX=.device-experts-NAME: the runs go to that folder instead, so one task can train under two settings side
    # by side (EX=.device-experts-quiet SETS='ppo.init_action_std=0.3' experts-start adroit-pen); collect it with
    # the same EX, and put its TASK.tar in .device/experts-NAME/ for the next machine to resume.
    ex=$(realpath -m "${EX:-.device-experts}")
    mkdir -p "$ex"
    # Checked before any process starts: a missing package otherwise shows only in each task's log, after the
    # call has slept (2026-12-25: ml_collections, which pack did not download then).
    python3 -c "import brax.training.agents.ppo.train" \
      || { echo "brax's PPO does not import on this machine (see above): no expert started" >&2; exit 1; }
    nvidia-smi --query-gpu=name,memory.total --format=csv
    # SETS='ppo.num_evals=21 ...' adds config overrides (more evaluations save more often under a short BUDGET).
    sets=(); for kv in ${SETS:-}; do sets+=(-s "$kv"); done
    for task in "${@:2}"; do
      resume=(); [ -f "$ex/$task/expert.safetensors" ] && resume=(--resume)
      # Each process gets its own Warp kernel cache: two compiling the same kernels into one could race. Another
      # folder's runs start from a copy of the kernels setup unpacked (pack's, or a machine's that came back).
      if [ ! -d "$ex/warp-$task" ] && [ -d ".device-experts/warp-$task" ]; then
        cp -r ".device-experts/warp-$task" "$ex/"
      fi
      WARP_CACHE_PATH=$ex/warp-$task XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 \
        setsid nohup python3 -m afro expert train --task "$task" --quiet --max-seconds "${BUDGET:-900}" \
        ${NO_EVAL:+--no-eval} "${resume[@]}" "${sets[@]}" -s out=\"$ex\" > "$ex/$task.log" 2>&1 < /dev/null &
      echo "started $task (pid $!)"
    done
    ;;
  experts-wait)
    # Waits up to $2 seconds (or until no expert process is left), then returns each task's log and run
    # directory (one tar per task: $OUT takes 8 files) of the folder EX (as experts-start's; one folder a call).
    ex=$(realpath -m "${EX:-.device-experts}")
    end=$(( $(date +%s) + ${2:-500} ))
    # Only this folder's processes (their `-s out="EX"`): another folder's may go on training.
    mine="afro expert train .*out=\"$ex\""
    while [ "$(date +%s)" -lt "$end" ] && pgrep -f "$mine" > /dev/null; do sleep 5; done
    pgrep -fa "$mine" | cut -c1-120 || echo "no expert process of $ex left"
    nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
    for log in "$ex"/*.log; do
      task=$(basename "$log" .log)
      echo "== $task"; grep -v "$WARP_NOISE" "$log" | tail -c 1500; echo
      echo "warp modules on cuda: $(grep -c "on device 'cuda.*(compiled)" "$log") compiled, $(grep -c "on device 'cuda.*(cached)" "$log") cached"
      python3 - "$ex/$task/curve.jsonl" <<'PY'
import json, sys
try:
    rows = [json.loads(l) for l in open(sys.argv[1])]
except OSError:
    sys.exit()
for r in rows:
    print(f"step {r['step']:>10}  goal steps {r.get('eval/episode_goal_achieved', 0):7.2f}  "
          f"return {r.get('eval/episode_reward', 0):9.1f}  sps {r.get('training/sps', 0):8.0f}  "
          f"kl {r.get('training/kl_mean', 0):.3g}  wall {r.get('walltime', 0):6.0f}")
PY
      cp "$log" "$OUT/"
      [ -d "$ex/$task" ] && tar -C "$ex" -cf "$OUT/$task.tar" "$task"
    done
    if [ "${CACHES:-0}" = 1 ]; then
      # The compiled Warp kernels and XLA executables, for a later machine to start warm.
      # shellcheck disable=SC2046
      return_archive warp-cache.tar.xz -C "$ex" $(cd "$ex" && ls -d warp-* 2>/dev/null)
      return_archive jax-cache.tar.xz -C "$PWD/.device-home" jax-cache
      ls -la "$OUT"
    fi
    ;;
  *)
    echo "usage: device-gpu.sh pack|repart|fit|slim|full|expert-carry DIR [NAME]|receive|setup|join NAME PREFIX OUT|trim DIR|bench|parallel|realworld|protocol TASK|protocol-start TASK|[PAIR=ema|ddim|starts] variants-start TASK FILE|pair-after RUNS FILE|stop METHOD...|protocol-wait SECONDS|protocol-return demos|pretrain [METHOD]|protocol-carry FILES_AT...|resume|expert TASK|experts-start TASK...|experts-wait SECONDS" >&2
    exit 2
    ;;
esac
