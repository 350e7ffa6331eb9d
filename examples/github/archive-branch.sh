#!/usr/bin/env bash
# Keep the audit archive on a branch of a git repository, so every scheduled re-audit sees
# the entries, the approvals and the log of the runs before it (a runner's workspace is
# thrown away after each job; a cache can be evicted; a branch keeps its history).
#
#   archive-branch.sh restore DIR REMOTE [BRANCH]   clone BRANCH into DIR (or start it)
#   archive-branch.sh save    DIR                   commit DIR and push it back
#
# REMOTE is a git URL or path (in GitHub Actions: https://x-access-token:TOKEN@github.com/
# OWNER/REPO). BRANCH defaults to audit-archive.
set -euo pipefail
action=${1:?restore or save}
dir=${2:?archive checkout folder}
case "$action" in
  restore)
    remote=${3:?remote URL or path}
    branch=${4:-audit-archive}
    if git ls-remote --exit-code --heads "$remote" "$branch" >/dev/null 2>&1; then
      git clone --quiet --branch "$branch" --single-branch "$remote" "$dir"
    else
      git init --quiet "$dir"
      git -C "$dir" checkout --quiet -b "$branch"
      git -C "$dir" remote add origin "$remote"
    fi
    ;;
  save)
    branch=$(git -C "$dir" symbolic-ref --short HEAD)
    git -C "$dir" add -A
    if ! git -C "$dir" diff --cached --quiet; then
      git -C "$dir" -c user.name="waste-audit" -c user.email="waste-audit@localhost" \
        commit --quiet -m "audit archive $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    fi
    git -C "$dir" push --quiet origin "HEAD:refs/heads/$branch"
    ;;
  *)
    echo "usage: $0 restore DIR REMOTE [BRANCH] | save DIR" >&2
    exit 2
    ;;
esac
