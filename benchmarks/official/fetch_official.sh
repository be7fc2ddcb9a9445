#!/usr/bin/env bash
# Put the official UVA PyTorch code (ShuangLI59/unified_video_action) into .official/unified_video_action,
# pinned to commit 288e154 when the source has it. Only what the model path needs is kept: the
# unified_video_action/ package (minus env/, ~74 MB of Libero meshes) and the top-level text files.
# Nothing of it is tracked: .official/ is git-ignored and fetched again whenever needed.
#
#   bash benchmarks/official/fetch_official.sh [SRC]
#
# SRC: a git URL (default https://github.com/ShuangLI59/unified_video_action) or a local git dir
# (bare or not), e.g. a mirror. Override the pin with UVA_OFFICIAL_REV=<rev>.
set -euo pipefail
cd "$(dirname "$0")/../.."

SRC="${1:-https://github.com/ShuangLI59/unified_video_action}"
PIN="${UVA_OFFICIAL_REV:-288e154}"
DEST=.official/unified_video_action

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

echo "fetch_official: cloning $SRC"
if [ -d "$SRC" ]; then
  git clone -q --bare "$SRC" "$tmp/src.git"
else
  git clone -q --bare --filter=blob:none "$SRC" "$tmp/src.git"
fi

if rev="$(git -C "$tmp/src.git" rev-parse -q --verify "$PIN^{commit}")"; then
  echo "fetch_official: pinned commit $rev"
else
  rev="$(git -C "$tmp/src.git" rev-parse HEAD)"
  echo "fetch_official: WARNING: $PIN not in $SRC; using HEAD $rev" >&2
fi

rm -rf "$DEST"
mkdir -p "$DEST"
keep=(unified_video_action)
for f in LICENSE README.md setup.py conda_environment.yml; do
  if git -C "$tmp/src.git" cat-file -e "$rev:$f" 2>/dev/null; then keep+=("$f"); fi
done
# checkout with pathspecs reads only the blobs it writes (a partial clone fetches just those; a mirror that
# lacks the big blobs, e.g. prepared_data/*.pt or env/ meshes, still works)
git --git-dir="$tmp/src.git" --work-tree="$DEST" checkout -q "$rev" -- "${keep[@]}" \
  ':(exclude)unified_video_action/env'  # simulator assets: not on the model path
echo "$rev" >"$DEST/OFFICIAL_COMMIT"

echo "fetch_official: $DEST at $rev ($(du -sh "$DEST" | cut -f1), $(find "$DEST" -type f | wc -l) files)"
