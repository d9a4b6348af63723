#!/usr/bin/env bash
# torch.compile's on-disk cache (inductor's FX graph / AOTAutograd entries and the Triton
# kernels it built, all under TORCHINDUCTOR_CACHE_DIR, default /tmp/twins-inductor here) carried
# from one device lease to the next, so a later lease on the same card, torch and Triton spends
# no time compiling what an earlier one compiled (a cold compile of the Tiny model was ~2 min per
# shape on the H100; the session job compiles 5-7 shapes / settings). Cache keys are inductor's
# own (torch and Triton versions, the card, the graph): an entry that does not match is a miss,
# never a wrong result.
#   compile_cache.sh save FILE [MAX_MIB]   xz the cache dir into FILE if it packs into MAX_MIB
#                                          (default 15: one file back from a device call is at
#                                          most 16 MiB); else no FILE, exit 4
#   compile_cache.sh restore FILE          unpack FILE into the cache dir (once per dir)
# Each lease saves the restored entries plus its new ones, so the archive grows; once it is over
# MAX_MIB nothing is saved (the job's steps.log says so) and the next lease starts cold.
# Trust: the cache holds Python that inductor runs; restore only archives this job saved.
set -uo pipefail
dir=${TORCHINDUCTOR_CACHE_DIR:-/tmp/twins-inductor}
cmd=${1:-}; file=${2:?usage: compile_cache.sh save FILE [MAX_MIB] | compile_cache.sh restore FILE}
case "$cmd" in
  save)
    max=${3:-15}
    [ -d "$dir" ] || { echo "compile_cache.sh: no cache dir $dir to save" >&2; exit 3; }
    python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name() if torch.cuda.is_available() else 'cpu')" \
      > "$dir/twins-cache-info.txt" 2>/dev/null
    # a cache far beyond what xz could pack small enough is not compressed at all (xz packs the
    # text-heavy cache ~5-8x; 12x the limit is out of reach), and packing is time-boxed (PACK_S)
    raw=$(du -sk "$dir" | cut -f1)
    if [ "$raw" -gt $((max * 1024 * 12)) ]; then
      echo "compile_cache.sh: the cache holds $((raw / 1024)) MiB, too much to pack into $max MiB: not saved" >&2; exit 4
    fi
    if ! timeout "${PACK_S:-180}" bash -c 'tar -C "$0" -cf - . | xz -T0 -6 > "$1"' "$dir" "$file.part"; then
      rm -f "$file.part"; echo "compile_cache.sh: packing failed or ran past ${PACK_S:-180} s: not saved" >&2; exit 1
    fi
    size=$(stat -c %s "$file.part")
    if [ "$size" -gt $((max * 1024 * 1024)) ]; then
      rm -f "$file.part"
      echo "compile_cache.sh: the cache packs into $((size / 1024 / 1024)) MiB, over $max MiB: not saved" >&2; exit 4
    fi
    mv -f "$file.part" "$file"
    echo "compile_cache.sh: saved $(find "$dir" -type f | wc -l) files of $dir into $file ($((size / 1024)) KiB)" ;;
  restore)
    [ -f "$file" ] || { echo "compile_cache.sh: no archive $file" >&2; exit 3; }
    if [ -f "$dir/.twins-restored" ]; then echo "compile_cache.sh: $dir already restored"; exit 0; fi
    mkdir -p "$dir" && tar -C "$dir" -xJf "$file" || exit 1
    touch "$dir/.twins-restored"
    echo "compile_cache.sh: restored $(find "$dir" -type f | wc -l) files into $dir ($(cat "$dir/twins-cache-info.txt" 2>/dev/null))" ;;
  *) echo "compile_cache.sh: the first argument must be save or restore, got '${cmd}'" >&2; exit 2 ;;
esac
