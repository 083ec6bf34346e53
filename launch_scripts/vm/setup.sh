#!/usr/bin/env bash
# Set up the throw-away qemu VM that gives tests a real SocketCAN vcan0 on a host whose kernel has
# no CAN support (issue 5). Idempotent and quick when already done; run it before `vcan-vm`.
#
# What it does:
#   1. apt-get install the host tools that are missing (apt-get update only if an install or a look-up
#      fails): qemu-system-x86 busybox-static xz-utils can-utils kmod.
#   2. Resolves the current Debian kernel from linux-image-amd64's dependency (never a pinned
#      version), `apt-get download`s it and extracts only vmlinuz and the module folders the guest
#      needs into the cache, then `depmod -b`.
#   3. Builds a tiny initramfs (cpio newc, gzip): static busybox, launch_scripts/vm/init as /init, and
#      the modules listed in GUEST_MODULES plus their dependencies (modprobe --show-depends).
#   4. Decompresses vmlinux out of the bzImage so the runner can boot it through its PVH entry point
#      (skips the ~3 s in-guest decompression under TCG when no qboot.rom is available).
#
# Cache folder: $BTMS_VM_CACHE, default ${XDG_CACHE_HOME:-~/.cache}/btms-hil/vm-<hash of this script and
# init>: one per machine and set-up version, shared by every clone (a fresh clone boots at once).
# Usage: launch_scripts/vm/setup.sh [--force]     (--force rebuilds the kernel cache and initramfs)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PROJECT_DIR="$(cd "$HERE/../.." && pwd)"
# Hash of everything the built artefacts depend on: this script and the guest's init.
inputs_hash() { cat "$HERE/setup.sh" "$HERE/init" | sha256sum | cut -d' ' -f1; }
INPUTS_HASH="$(inputs_hash)"
CACHE="${BTMS_VM_CACHE:-${XDG_CACHE_HOME:-${HOME:-/tmp}/.cache}/btms-hil/vm-${INPUTS_HASH:0:12}}"
HOST_PACKAGES=(qemu-system-x86 busybox-static xz-utils can-utils kmod)
# Guest kernel modules: PCI virtio transport, 9p over virtio, overlayfs, CAN core/raw/bcm, vcan.
GUEST_MODULES=(virtio_pci 9pnet_virtio 9p overlay can can_raw can_bcm vcan)
# Module folders (below lib/modules/<ver>/kernel/) that hold GUEST_MODULES and their dependencies.
MODULE_DIRS=(drivers/virtio net/9p fs/9p fs/netfs fs/fscache fs/overlayfs net/can drivers/net/can)

FORCE=0
for arg in "$@"; do
    case "$arg" in
        --force) FORCE=1 ;;
        -h|--help) awk 'NR > 1 && !/^#/ { exit } NR > 1 { sub(/^# ?/, ""); print }' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "setup.sh: unknown argument '$arg' (allowed: --force, --help)" >&2; exit 2 ;;
    esac
done

log() { echo "vm-setup: $*" >&2; }

need_root() {
    if [ "$(id -u)" != 0 ]; then
        log "need root to $1 (run: sudo $0)"; exit 2
    fi
}

APT_UPDATED=0
apt_update_once() {
    if [ "$APT_UPDATED" = 0 ]; then
        log "apt-get update"
        # A third-party source that is unreachable must not stop us: the retried command decides.
        apt-get update -qq >&2 || log "apt-get update reported errors (continuing)"
        APT_UPDATED=1
    fi
}

# --- 1. host packages ------------------------------------------------------------------------
missing_packages() {
    local p
    for p in "${HOST_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || echo "$p"
    done
}

install_packages() {
    local missing
    missing="$(missing_packages | tr '\n' ' ')"
    [ -z "${missing// /}" ] && return 0
    need_root "install $missing"
    log "installing $missing"
    export DEBIAN_FRONTEND=noninteractive
    # shellcheck disable=SC2086
    if ! apt-get install -y -qq --no-install-recommends $missing >&2; then
        apt_update_once
        # shellcheck disable=SC2086
        apt-get install -y -qq --no-install-recommends $missing >&2
    fi
}

# --- 2. kernel -------------------------------------------------------------------------------
resolve_kernel_package() {
    # linux-image-amd64 (metapackage) depends on exactly one linux-image-<ver>-amd64.
    apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '$1 == "Depends:" && $2 ~ /^linux-image-[0-9]/ { print $2; exit }'
}

fetch_kernel() {
    local pkg="$1" ver="$2" tmp deb kdir="$CACHE/kernel/$2"
    tmp="$(mktemp -d "$CACHE/download.XXXXXX")"
    # apt-get downloads as the _apt user where it may write the folder (else it warns).
    chmod 755 "$tmp"
    chown _apt "$tmp" 2>/dev/null || true
    log "downloading $pkg"
    if ! (cd "$tmp" && apt-get download -qq "$pkg" >&2 2>/dev/null); then
        apt_update_once
        (cd "$tmp" && apt-get download -qq "$pkg" >&2)
    fi
    deb="$(ls "$tmp"/*.deb)"
    rm -rf "$kdir.partial"
    mkdir -p "$kdir.partial"
    local members=("./boot/vmlinuz-$ver" "./boot/System.map-$ver"
                   "./lib/modules/$ver/modules.builtin" "./lib/modules/$ver/modules.builtin.modinfo"
                   "./lib/modules/$ver/modules.order")
    local d
    for d in "${MODULE_DIRS[@]}"; do members+=("./lib/modules/$ver/kernel/$d"); done
    log "extracting vmlinuz and ${#MODULE_DIRS[@]} module folders"
    dpkg-deb --fsys-tarfile "$deb" | tar -x -C "$kdir.partial" "${members[@]}"
    rm -rf "$tmp"
    # Debian may compress modules (.ko.xz); busybox insmod needs plain .ko files.
    find "$kdir.partial/lib/modules" -name '*.ko.xz' -exec xz -d {} +
    # Debian ships a stub System.map, so depmod cannot check symbols against the kernel here; a
    # dependency outside MODULE_DIRS shows up in the smoke boot at the end ("insmod X failed").
    depmod -b "$kdir.partial" "$ver"
    rm -rf "$kdir"
    mv "$kdir.partial" "$kdir"
}

# Decompress the kernel proper out of the bzImage (like the kernel's scripts/extract-vmlinux): an ELF
# vmlinux with a PVH note lets qemu jump straight into the kernel without the in-guest decompressor.
extract_vmlinux() {
    local bz="$1" out="$2" magic off
    for magic in "fd377a585a00:xz -dc" "1f8b0800:gzip -dc" "28b52ffd:zstd -dc"; do
        local hex="${magic%%:*}" cmd="${magic#*:}"
        # Byte offsets of the compression magic (grep -P on raw bytes; python3 is not guaranteed here).
        for off in $(LC_ALL=C grep -obUaP "$(echo "$hex" | sed 's/../\\x&/g')" "$bz" | cut -d: -f1); do
            if tail -c +"$((off + 1))" "$bz" | $cmd 2>/dev/null > "$out.tmp"; [ -s "$out.tmp" ] \
                && [ "$(head -c 4 "$out.tmp" | od -An -tx1 | tr -d ' ')" = 7f454c46 ]; then
                mv "$out.tmp" "$out"; return 0
            fi
        done
    done
    rm -f "$out.tmp"
    return 1
}

# --- 3. initramfs ----------------------------------------------------------------------------
build_initramfs() {
    local ver="$1" kdir="$CACHE/kernel/$1" root ko list
    root="$(mktemp -d "$CACHE/initramfs.XXXXXX")"
    mkdir -p "$root"/{bin,dev,proc,sys,ctl,mnt,newroot,lib/modules}
    cp /bin/busybox "$root/bin/busybox"
    cp "$HERE/init" "$root/init"
    chmod 755 "$root/init" "$root/bin/busybox"
    # Load order: dependencies first, each module once (modprobe prints "insmod /path/x.ko").
    list="$root/lib/modules/load.list"
    : > "$list"
    local m
    for m in "${GUEST_MODULES[@]}"; do
        modprobe -d "$kdir" -S "$ver" --show-depends "$m" > "$root/deps.txt" 2>&1 || {
            cat "$root/deps.txt" >&2; log "module '$m' not found in the extracted folders"; exit 1; }
        while read -r kind ko _; do
            [ "$kind" = insmod ] || continue   # "builtin x" lines need nothing
            ko="$(basename "$ko")"
            grep -qx "$ko" "$list" || { echo "$ko" >> "$list"; \
                cp "$(find "$kdir/lib/modules/$ver" -name "$ko" | head -n1)" "$root/lib/modules/"; }
        done < "$root/deps.txt"
    done
    rm -f "$root/deps.txt"
    (cd "$root" && ln -s busybox bin/sh && find . | sort | busybox cpio -o -H newc 2>/dev/null) \
        | gzip -1 > "$CACHE/initramfs.cpio.gz.tmp"
    mv "$CACHE/initramfs.cpio.gz.tmp" "$CACHE/initramfs.cpio.gz"
    rm -rf "$root"
}

main() {
    mkdir -p "$CACHE"
    # One set-up at a time (a Makefile and a test fixture may start it together).
    exec 9> "$CACHE/.lock"
    flock 9
    rm -rf "$CACHE"/download.* "$CACHE"/initramfs.??????
    local stamp="$CACHE/ready" hash
    hash="$INPUTS_HASH"
    if [ "$FORCE" = 0 ] && [ -z "$(missing_packages)" ] && [ -f "$stamp" ] \
        && grep -qx "inputs=$hash" "$stamp"; then
        log "already set up ($(grep '^kernel=' "$stamp"), cache $CACHE)"
        return 0
    fi
    rm -f "$stamp"
    install_packages

    local pkg ver
    pkg="$(resolve_kernel_package)"
    if [ -z "$pkg" ]; then apt_update_once; pkg="$(resolve_kernel_package)"; fi
    [ -n "$pkg" ] || { log "cannot resolve the kernel package from linux-image-amd64 (apt-cache depends)"; exit 1; }
    ver="${pkg#linux-image-}"
    if [ "$FORCE" = 1 ] || [ ! -f "$CACHE/kernel/$ver/boot/vmlinuz-$ver" ]; then
        need_root "download the kernel"
        fetch_kernel "$pkg" "$ver"
    else
        log "kernel $ver already in the cache"
    fi
    local kdir="$CACHE/kernel/$ver"
    if [ ! -f "$kdir/vmlinux" ]; then
        extract_vmlinux "$kdir/boot/vmlinuz-$ver" "$kdir/vmlinux" \
            || log "could not decompress vmlinux (the runner falls back to the bzImage)"
    fi
    build_initramfs "$ver"
    # Old kernels (a previous security update) are not needed any more.
    local old
    for old in "$CACHE"/kernel/*; do
        [ "$old" = "$kdir" ] || rm -rf "$old"
    done
    ln -sfn "kernel/$ver" "$CACHE/current"
    printf 'kernel=%s\ninputs=%s\n' "$ver" "$hash" > "$stamp"
    # Smoke boot: every module loads, the shares mount, vcan0 comes up, the status comes back.
    local t0 out
    t0=$(date +%s%N)
    # the smoke boot's budget: 60 s on the idle reference machine, scaled by the speed now when the
    # project's python is there (tests/_shared.py), else 3x (a busy host boots the guest slower)
    local boot_s=180
    [ -x "$PROJECT_DIR/.venv/bin/python" ] && boot_s="$("$PROJECT_DIR/.venv/bin/python" "$PROJECT_DIR/tests/_shared.py" 60 \
        2>/dev/null || echo 180)"
    if ! out="$("$PROJECT_DIR/launch_scripts/vcan-vm" --timeout "$boot_s" -- /bin/sh -c 'test -e /sys/class/net/vcan0 && echo vcan0-ok' 2>&1)" \
        || ! grep -q vcan0-ok <<< "$out"; then
        rm -f "$stamp"
        echo "$out" >&2
        log "smoke boot failed (output above)"; exit 1
    fi
    log "smoke boot ok in $(( ($(date +%s%N) - t0) / 1000000 )) ms"
    log "ready: kernel $ver, initramfs $(du -h "$CACHE/initramfs.cpio.gz" | cut -f1), cache $CACHE"
}

main
