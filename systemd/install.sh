#!/usr/bin/env bash
# Install (or update) towerwatch on a unit: the service user, /opt/towerwatch/venv,
# /etc/towerwatch, the systemd unit and the OAK udev rule. Idempotent: running it again
# updates the code and the unit files and leaves the user, config and state alone.
#
#   sudo systemd/install.sh [--dry-run] [--wheels DIR] [--start] [--no-enable]
#                           [--prefix /opt/towerwatch] [--python python3.11]
#
#   --dry-run    print what would be done, change nothing (no root needed)
#   --wheels DIR install offline from a wheelhouse (pip --no-index --find-links DIR);
#                without it, pip installs this checkout and fetches dependencies from its index
#   --start      (re)start the service at the end
#   --no-enable  do not enable the service at boot
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PREFIX=/opt/towerwatch
PYTHON=""
WHEELS=""
DRY=0
START=0
ENABLE=1
USER_NAME=towerwatch
ETC_DIR=/etc/towerwatch
UNIT_DIR=/etc/systemd/system
UDEV_DIR=/etc/udev/rules.d

usage() { sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --start) START=1 ;;
        --no-enable) ENABLE=0 ;;
        --prefix) PREFIX="${2:?--prefix needs a path}"; shift ;;
        --python) PYTHON="${2:?--python needs an interpreter}"; shift ;;
        --wheels) WHEELS="${2:?--wheels needs a folder}"; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
    shift
done

say() { printf '%s\n' "$*"; }
run() {
    if [ "$DRY" = 1 ]; then
        printf '+'; printf ' %q' "$@"; printf '\n'
    else
        "$@"
    fi
}
# install a file only when it differs; prints whether it changed
put() {  # put MODE OWNER:GROUP SRC DST
    local mode="$1" owner="$2" src="$3" dst="$4"
    if [ -f "$dst" ] && cmp -s "$src" "$dst"; then
        say "unchanged: $dst"
        return 1
    fi
    run install -D -m "$mode" -o "${owner%%:*}" -g "${owner##*:}" "$src" "$dst"
    return 0
}

if [ "$DRY" = 0 ] && [ "$(id -u)" != 0 ]; then
    echo "install.sh: run as root (or with --dry-run)" >&2
    exit 1
fi
if [ -z "$PYTHON" ]; then
    for p in python3.11 python3; do
        if command -v "$p" >/dev/null 2>&1; then PYTHON="$p"; break; fi
    done
fi
[ -n "$PYTHON" ] || { echo "install.sh: no python3.11 / python3 found" >&2; exit 1; }
"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || { echo "install.sh: $PYTHON is older than 3.11" >&2; exit 1; }
for f in systemd/towerwatch.service systemd/99-towerwatch-oak.rules config/default.toml pyproject.toml; do
    [ -f "$SRC/$f" ] || { echo "install.sh: $SRC/$f missing; run from a towerwatch checkout" >&2; exit 1; }
done
HAVE_SYSTEMD=0; [ -d /run/systemd/system ] && HAVE_SYSTEMD=1
[ "$DRY" = 1 ] && say "# dry run: nothing is changed"

say "== user and groups"
if getent group "$USER_NAME" >/dev/null; then say "group $USER_NAME exists"; else
    run groupadd --system "$USER_NAME"; fi
if id -u "$USER_NAME" >/dev/null 2>&1; then say "user $USER_NAME exists"; else
    run useradd --system --gid "$USER_NAME" --home-dir /var/lib/towerwatch --no-create-home \
        --shell /usr/sbin/nologin --comment "towerwatch unit daemon" "$USER_NAME"; fi
for g in dialout plugdev; do
    getent group "$g" >/dev/null || continue
    if id -nG "$USER_NAME" 2>/dev/null | tr ' ' '\n' | grep -qx "$g"; then
        say "$USER_NAME already in $g"
    else
        run usermod -aG "$g" "$USER_NAME"
    fi
done

say "== code: $PREFIX/venv"
run install -d -m 0755 "$PREFIX" "$PREFIX/docs"
if [ -x "$PREFIX/venv/bin/python" ]; then say "venv exists"; else
    run "$PYTHON" -m venv "$PREFIX/venv"; fi
# the library versions the release was tested and benched with (constraints.txt), on the unit too
if [ -n "$WHEELS" ]; then
    run "$PREFIX/venv/bin/pip" install --no-input --disable-pip-version-check --upgrade \
        --constraint "$SRC/constraints.txt" --no-index --find-links "$WHEELS" towerwatch
else
    run "$PREFIX/venv/bin/pip" install --no-input --disable-pip-version-check --upgrade \
        --constraint "$SRC/constraints.txt" "$SRC"
fi
for d in deploy.md ioboard.md; do
    [ -f "$SRC/docs/$d" ] && { put 0644 root:root "$SRC/docs/$d" "$PREFIX/docs/$d" || true; }
done

say "== configuration: $ETC_DIR"
run install -d -m 0750 -o root -g "$USER_NAME" "$ETC_DIR"
if [ -e "$ETC_DIR/unit.toml" ]; then say "keeping $ETC_DIR/unit.toml"; else
    run install -m 0640 -o root -g "$USER_NAME" "$SRC/config/default.toml" "$ETC_DIR/unit.toml"
    say "NOTE: edit $ETC_DIR/unit.toml ([unit] site, [source], [models] paths) before starting"
fi
if [ -d "$SRC/config/sites" ] && [ ! -e "$ETC_DIR/sites" ]; then
    run cp -r "$SRC/config/sites" "$ETC_DIR/sites"
    run chown -R "root:$USER_NAME" "$ETC_DIR/sites"
    run chmod -R u=rwX,g=rX,o= "$ETC_DIR/sites"
fi

say "== udev rule for OAK cameras"
if put 0644 root:root "$SRC/systemd/99-towerwatch-oak.rules" "$UDEV_DIR/99-towerwatch-oak.rules"; then
    if command -v udevadm >/dev/null 2>&1 || [ "$DRY" = 1 ]; then
        run udevadm control --reload-rules
        run udevadm trigger --subsystem-match=usb --attr-match=idVendor=03e7
    fi
fi

say "== systemd unit"
UNIT_CHANGED=0
put 0644 root:root "$SRC/systemd/towerwatch.service" "$UNIT_DIR/towerwatch.service" && UNIT_CHANGED=1
if [ "$HAVE_SYSTEMD" = 1 ] || [ "$DRY" = 1 ]; then
    [ "$UNIT_CHANGED" = 1 ] && run systemctl daemon-reload
    [ "$ENABLE" = 1 ] && run systemctl enable towerwatch.service
    [ "$START" = 1 ] && run systemctl restart towerwatch.service
else
    say "systemd is not running here: unit installed, not enabled"
fi
say "done. status: systemctl status towerwatch; logs: journalctl -u towerwatch -f"
