#!/usr/bin/env bash
# Build (once, cached) a tiny guest for a real vcan0 where the host kernel has no SocketCAN:
# Debian's stock kernel (booted as an ELF vmlinux), and an initramfs with busybox, the virtio/9p/CAN
# modules and an /init that brings vcan0 up and runs a job in the host's root over 9p.
# Output: tests/vcan/.cache/{vmlinux,initramfs.cpio.gz,KERNEL}. Needs: apt-get, dpkg, cpio, xz.
# Usage: tests/vcan/build.sh   (prints the cache folder; exit 0 when it is ready)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cache="$here/.cache"
mkdir -p "$cache"

pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
if [ -z "$pkg" ]; then
  apt-get update -qq >/dev/null 2>&1 || true
  pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
fi
[ -n "$pkg" ] || { echo "build.sh: cannot find Debian's linux-image package (apt-cache depends linux-image-amd64)" >&2; exit 3; }
key="$pkg $(sha256sum "$here/init" | cut -c1-16)"  # rebuild when the kernel or /init changes
if [ -f "$cache/KERNEL" ] && [ "$(cat "$cache/KERNEL")" = "$key" ] && [ -s "$cache/vmlinux" ] && [ -s "$cache/initramfs.cpio.gz" ]; then
  echo "$cache"
  exit 0
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
( cd "$work" && apt-get download "$pkg" busybox-static >/dev/null 2>&1 ) ||
  { echo "build.sh: apt-get download $pkg busybox-static failed" >&2; exit 3; }
dpkg -x "$work"/linux-image-*.deb "$work/k"
dpkg -x "$work"/busybox-static_*.deb "$work/bb"
ver=$(ls "$work/k/lib/modules" | head -1)

# the kernel, decompressed once: boot the ELF directly (saves ~3 s a boot)
vmlinuz="$work/k/boot/vmlinuz-$ver"
offset=$(grep -abo $'\xfd7zXZ\x00' "$vmlinuz" | head -1 | cut -d: -f1)
[ -n "$offset" ] || { echo "build.sh: no XZ stream in $vmlinuz" >&2; exit 3; }
tail -c +"$((offset + 1))" "$vmlinuz" | xz -dc --single-stream > "$cache/vmlinux.tmp" 2>/dev/null || true
[ -s "$cache/vmlinux.tmp" ] || { echo "build.sh: could not decompress the kernel" >&2; exit 3; }

root="$work/initramfs"
mkdir -p "$root"/{bin,dev,proc,sys,mnt,modules,tmp}
cp "$work/bb/bin/busybox" "$root/bin/busybox"
for m in virtio_ring virtio virtio_pci_legacy_dev virtio_pci_modern_dev virtio_pci virtio_mmio \
         9pnet 9pnet_virtio netfs fscache 9p can can-raw can-dev vcan; do
  f=$(find "$work/k/lib/modules/$ver" -name "$m.ko*" | head -1)
  [ -n "$f" ] || { echo "build.sh: module $m not found in $pkg" >&2; exit 3; }
  case "$f" in
    *.xz) xz -dc "$f" > "$root/modules/$m.ko" ;;
    *) cp "$f" "$root/modules/$m.ko" ;;
  esac
  echo "$m" >> "$root/modules/order"
done
cp "$here/init" "$root/init"
chmod +x "$root/init" "$root/bin/busybox"
( cd "$root" && find . | cpio -o -H newc --quiet | gzip -1 > "$cache/initramfs.cpio.gz.tmp" )
mv "$cache/vmlinux.tmp" "$cache/vmlinux"
mv "$cache/initramfs.cpio.gz.tmp" "$cache/initramfs.cpio.gz"
echo "$key" > "$cache/KERNEL"
echo "$cache"
