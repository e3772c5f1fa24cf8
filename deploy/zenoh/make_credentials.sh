#!/usr/bin/env bash
# Zenoh credentials for the car: one user per service plus the laptop, random passwords, never committed.
#
#   deploy/zenoh/make_credentials.sh SECRETS_DIR [EXTRA_USER ...]
#
# Writes SECRETS_DIR/NAME.env (FSD_ZENOH_USER / FSD_ZENOH_PASSWORD; docker-compose hands each container only
# its own file) and SECRETS_DIR/users.txt (user:password per line, the router's dictionary_file), mode 600.
# Existing NAME.env files are kept, so re-running it adds users without changing anyone's password; delete a
# NAME.env and re-run to rotate that password. A new laptop user also goes into the "laptop" subject of
# deploy/zenoh/router.json5, or the router refuses everything it does.
set -euo pipefail

if [[ $# -lt 1 ]]; then
  echo "usage: $0 SECRETS_DIR [EXTRA_USER ...]" >&2
  exit 2
fi
dir=$1
shift
users=(gateway ins lidar estimator slam planner control sim recorder laptop "$@")
mkdir -p "$dir"
umask 077

for user in "${users[@]}"; do
  if [[ ! $user =~ ^[a-z][a-z0-9_-]{0,31}$ ]]; then
    echo "$0: bad user name '$user' (lower-case letters, digits, _ and -, at most 32)" >&2
    exit 2
  fi
  file="$dir/$user.env"
  if [[ ! -s $file ]]; then
    printf 'FSD_ZENOH_USER=%s\nFSD_ZENOH_PASSWORD=%s\n' "$user" "$(openssl rand -hex 16)" > "$file"
  fi
done

tmp="$dir/users.txt.tmp"
: > "$tmp"
for file in "$dir"/*.env; do
  user=$(sed -n 's/^FSD_ZENOH_USER=//p' "$file")
  password=$(sed -n 's/^FSD_ZENOH_PASSWORD=//p' "$file")
  if [[ -z $user || -z $password ]]; then
    echo "$0: $file lacks FSD_ZENOH_USER or FSD_ZENOH_PASSWORD" >&2
    exit 2
  fi
  printf '%s:%s\n' "$user" "$password" >> "$tmp"
done
mv "$tmp" "$dir/users.txt"
echo "$(wc -l < "$dir/users.txt") users in $dir/users.txt"
