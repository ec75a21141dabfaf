#!/usr/bin/env bash
# Run WORKDIR/job.sh inside the vcan guest (tests/vcan/build.sh builds it once) and exit with the
# job's exit code. The guest sees this machine's root read-only and WORKDIR writable at its own
# path, with vcan0 up. Output: WORKDIR/job.log (the job), WORKDIR/console.log (the guest).
# Usage: tests/vcan/run.sh WORKDIR    (VCAN_TIMEOUT, seconds, default 900)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
work="$(cd "$1" && pwd)"
[ -f "$work/job.sh" ] || { echo "run.sh: $work/job.sh not found" >&2; exit 2; }
command -v qemu-system-x86_64 >/dev/null || { echo "run.sh: qemu-system-x86_64 not installed (apt-get install qemu-system-x86)" >&2; exit 3; }
cache="$("$here/build.sh")"
repo="$(cd "$here/../.." && pwd)"
rm -f "$work/job.rc"
timeout "${VCAN_TIMEOUT:-900}" qemu-system-x86_64 -accel tcg -machine q35 -cpu max -smp 1 -m 1536 \
  -nographic -nodefaults -serial stdio -nic none -no-reboot \
  -kernel "$cache/vmlinux" -initrd "$cache/initramfs.cpio.gz" \
  -append "console=ttyS0 quiet panic=-1 tsc=reliable no_timer_check coneracer.work=$work coneracer.repo=$repo" \
  -fsdev local,id=hostroot,path=/,readonly=on,multidevs=remap,security_model=none \
  -device virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot \
  -fsdev local,id=work,path="$work",multidevs=remap,security_model=none \
  -device virtio-9p-pci,fsdev=work,mount_tag=work > "$work/console.log" 2>&1 || true
[ -f "$work/job.rc" ] || { echo "run.sh: the guest did not finish the job (see $work/console.log)" >&2; exit 4; }
exit "$(cat "$work/job.rc")"
