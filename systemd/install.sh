#!/usr/bin/env bash
# Install the companion flight stack as a systemd service on the robot computer.
#
# What it does (each step is skipped when already done, so running it again is safe):
#   1. the `companion` system user and group, member of `dialout` (serial ports)       [only with --root /]
#   2. /etc/companion/ root:companion 0750; companion.yaml (from companion.yaml.example when present) and
#      companion.env 0640, written only if absent; secret files (--key, existing *.key) 0600 companion:companion
#   3. /etc/systemd/system/companion.service (ExecStart=PREFIX/venv/bin/companion run --config ...) and
#      companion-vision.service (the vision bridge: ... companion vision-bridge --config ...)
#   4. /etc/udev/rules.d/99-u2d2-latency.rules (FTDI latency timer 1 ms)
#   5. with --with-can: /etc/systemd/network/80-can0.network (can0 at 1 Mbit/s by systemd-networkd)
#   6. systemctl daemon-reload, udevadm control --reload, systemctl enable companion  [only with --root /]
#      and companion-vision (its ExecCondition= skips it while companion.yaml leaves the vision to the companion)
# It never starts the service, never overwrites a configuration or key file it was not given, and keeps a
# `.bak` copy of a unit, rule or network file it replaces with different content (put local changes in a
# drop-in: `systemctl edit companion`). The Python environment is not created here: install the package with
#   python3 -m venv /opt/companion/venv && /opt/companion/venv/bin/pip install /path/to/checkout
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: install.sh [options]

  --dry-run       print what would be done, change nothing
  --root DIR      install into DIR instead of / (tests, image builds): no user creation, no ownership
                  changes, no systemctl/udevadm
  --prefix DIR    where the companion venv lives (default /opt/companion): ExecStart=DIR/venv/bin/companion
  --with-can      also install the systemd-networkd file bringing can0 up at 1 Mbit/s
  --key FILE      copy a secret (e.g. the MAVLink signing key) into /etc/companion/, 0600 companion:companion;
                  may be repeated; an existing file of the same name is replaced (you asked for it)
  --no-enable     install but do not `systemctl enable` the unit
  -h, --help      this text
EOF
}

SERVICE_USER=companion
DEFAULT_PREFIX=/opt/companion
SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)

DRY_RUN=0
ROOT=/
PREFIX=$DEFAULT_PREFIX
WITH_CAN=0
ENABLE=1
KEYS=()

die() { printf 'install.sh: error: %s\n' "$*" >&2; exit 1; }
note() { printf 'install.sh: %s\n' "$*"; }

# Every change goes through run: printed (shell-quoted), then executed unless --dry-run.
run() {
    printf '+'
    printf ' %q' "$@"
    printf '\n'
    if ! ((DRY_RUN)); then
        "$@"
    fi
}

parse_args() {
    while (($#)); do
        case $1 in
            --dry-run) DRY_RUN=1 ;;
            --root) (($# >= 2)) || die "--root needs a directory"; ROOT=$2; shift ;;
            --prefix) (($# >= 2)) || die "--prefix needs a directory"; PREFIX=$2; shift ;;
            --with-can) WITH_CAN=1 ;;
            --key) (($# >= 2)) || die "--key needs a file"; KEYS+=("$2"); shift ;;
            --no-enable) ENABLE=0 ;;
            -h | --help) usage; exit 0 ;;
            *) usage >&2; die "unknown option: $1" ;;
        esac
        shift
    done
    [[ -d $ROOT ]] || die "--root $ROOT is not a directory"
    ROOT=$(cd "$ROOT" && pwd)
    # The prefix is substituted into the unit with sed and must be a plain absolute path.
    [[ $PREFIX =~ ^/[A-Za-z0-9._/-]*$ ]] || die "--prefix must be an absolute path of [A-Za-z0-9._/-], got: $PREFIX"
    PREFIX=${PREFIX%/}
    local key
    for key in "${KEYS[@]}"; do
        [[ -f $key ]] || die "--key $key is not a file"
    done
}

# Path of a target inside the install root.
target() { printf '%s%s' "${ROOT%/}" "$1"; }

on_live_system() { [[ $ROOT == / ]]; }

ensure_user() {
    if ! on_live_system; then
        note "alternate root $ROOT: not creating user '$SERVICE_USER' (run install.sh on the target to create it)"
        return
    fi
    getent group dialout >/dev/null || die "group 'dialout' does not exist on this system"
    if getent passwd "$SERVICE_USER" >/dev/null; then
        note "user '$SERVICE_USER' exists"
    else
        run useradd --system --user-group --home-dir /var/lib/companion --no-create-home \
            --shell /usr/sbin/nologin --comment "Companion flight stack" "$SERVICE_USER"
    fi
    if getent passwd "$SERVICE_USER" >/dev/null && id -nG "$SERVICE_USER" | tr ' ' '\n' | grep -qx dialout; then
        note "user '$SERVICE_USER' is in group dialout"
    else
        run usermod --append --groups dialout "$SERVICE_USER"
    fi
}

# Ownership options for `install`: only on the live system (the user does not exist in an alternate root).
owner() { # owner USER GROUP
    if on_live_system; then
        printf '%s\n' -o "$1" -g "$2"
    fi
}

# install_file MODE USER GROUP SRC DEST: replace DEST, keeping DEST.bak when the content differs.
install_file() {
    local mode=$1 user=$2 group=$3 src=$4 dest=$5
    local -a own
    mapfile -t own < <(owner "$user" "$group")
    if [[ -e $dest ]] && cmp -s "$src" "$dest"; then
        note "unchanged: $dest"
    elif [[ -e $dest ]]; then
        note "replacing $dest (previous version kept as $dest.bak)"
        run cp -p "$dest" "$dest.bak"
    fi
    run install -m "$mode" "${own[@]}" "$src" "$dest"
}

# install_new MODE USER GROUP SRC DEST: create DEST only if absent; an existing one keeps its content.
install_new() {
    local mode=$1 user=$2 group=$3 src=$4 dest=$5
    local -a own
    mapfile -t own < <(owner "$user" "$group")
    if [[ -e $dest ]]; then
        note "keeping existing $dest"
        fix_mode "$mode" "$user" "$group" "$dest"
    else
        run install -m "$mode" "${own[@]}" "$src" "$dest"
    fi
}

# fix_mode MODE USER GROUP PATH: tighten an existing file to the expected mode (and owner on the live system).
fix_mode() {
    local mode=$1 user=$2 group=$3 path=$4
    run chmod "$mode" "$path"
    if on_live_system; then
        run chown "$user:$group" "$path"
    fi
}

make_dir() { # make_dir MODE USER GROUP DIR
    local mode=$1 user=$2 group=$3 dir=$4
    local -a own
    mapfile -t own < <(owner "$user" "$group")
    run install -d -m "$mode" "${own[@]}" "$dir"
}

install_config() {
    local etc
    etc=$(target /etc/companion)
    make_dir 0750 root "$SERVICE_USER" "$etc"
    if [[ -f $SRC/companion.yaml.example ]]; then
        install_new 0640 root "$SERVICE_USER" "$SRC/companion.yaml.example" "$etc/companion.yaml"
    elif [[ -e $etc/companion.yaml ]]; then
        fix_mode 0640 root "$SERVICE_USER" "$etc/companion.yaml"
    else
        note "no $SRC/companion.yaml.example: write $etc/companion.yaml yourself before starting the service"
    fi
    install_new 0640 root "$SERVICE_USER" "$WORK/companion.env" "$etc/companion.env"
    local key existing
    for key in "${KEYS[@]}"; do
        install_file 0600 "$SERVICE_USER" "$SERVICE_USER" "$key" "$etc/$(basename "$key")"
    done
    for existing in "$etc"/*.key; do
        [[ -e $existing ]] && fix_mode 0600 "$SERVICE_USER" "$SERVICE_USER" "$existing"
    done
    return 0
}

write_generated_files() {
    local unit
    for unit in companion.service companion-vision.service; do
        sed "s#$DEFAULT_PREFIX/venv/bin/companion#$PREFIX/venv/bin/companion#" "$SRC/$unit" >"$WORK/$unit"
    done
    cat >"$WORK/companion.env" <<'EOF'
# Environment of companion.service (systemd EnvironmentFile= syntax: KEY=value, one a line).
# The configuration itself is /etc/companion/companion.yaml.
#COMPANION_LOG_LEVEL=info
EOF
}

install_system_files() {
    make_dir 0755 root root "$(target /etc/systemd/system)"
    local unit
    for unit in companion.service companion-vision.service; do
        install_file 0644 root root "$WORK/$unit" "$(target "/etc/systemd/system/$unit")"
    done
    make_dir 0755 root root "$(target /etc/udev/rules.d)"
    install_file 0644 root root "$SRC/99-u2d2-latency.rules" "$(target /etc/udev/rules.d/99-u2d2-latency.rules)"
    if ((WITH_CAN)); then
        make_dir 0755 root root "$(target /etc/systemd/network)"
        install_file 0644 root root "$SRC/80-can0.network" "$(target /etc/systemd/network/80-can0.network)"
    fi
}

activate() {
    if ! on_live_system; then
        note "alternate root $ROOT: skipping systemctl and udevadm"
        return
    fi
    if [[ -d /run/systemd/system ]]; then
        run systemctl daemon-reload
        if ((ENABLE)); then
            run systemctl enable companion.service companion-vision.service
        fi
        if ((WITH_CAN)) && ! systemctl is-enabled --quiet systemd-networkd.service; then
            note "systemd-networkd is not enabled: 'systemctl enable --now systemd-networkd' to bring can0 up"
        fi
    else
        note "systemd is not running here: skipping daemon-reload and enable"
    fi
    if command -v udevadm >/dev/null; then
        run udevadm control --reload
        note "replug the U2D2 (or: udevadm trigger --subsystem-match=usb-serial --action=add) to apply the rule"
    fi
    if [[ ! -x $PREFIX/venv/bin/companion ]]; then
        note "$PREFIX/venv/bin/companion is missing: install the package there before starting the service"
    fi
}

main() {
    parse_args "$@"
    if ! ((DRY_RUN)) && on_live_system && ((EUID != 0)); then
        die "installing into / needs root (or use --dry-run, or --root DIR)"
    fi
    WORK=$(mktemp -d)
    trap 'rm -rf "$WORK"' EXIT
    write_generated_files
    ((DRY_RUN)) && note "dry run: nothing will be changed"
    ensure_user
    install_config
    install_system_files
    activate
    note "done; start with: systemctl start companion-vision companion (status: systemctl status companion)"
}

main "$@"
