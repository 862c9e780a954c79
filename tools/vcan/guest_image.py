"""Kernel fetch and initramfs build for the vcan QEMU guest (cached).

Layout under the cache folder (``~/.cache/mrr-hil/vcan`` by default, see run_suite.default_cache)::

    kernel/<package>_<version>/vmlinuz        unpacked from Debian's stock kernel .deb
    kernel/<package>_<version>/modules/*.ko   only the modules the guest needs
    kernel/<package>_<version>/modules.order  insertion order (dependencies first)
    initrd-<hash>.gz                          busybox + /init + the modules above
"""

from __future__ import annotations

import glob
import gzip
import hashlib
import io
import lzma
import os
import re
import shutil
import stat
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

# Modules the guest needs; their dependencies are resolved with modinfo.
# virtio_pci + 9pnet_virtio + 9p: the host root over virtio-9p.
# can_raw + vcan: the SocketCAN stack under test (pulls can, can_dev).
WANTED_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can_raw", "vcan")

HERE = Path(__file__).resolve().parent
INIT_SCRIPT = HERE / "guest_init.sh"


class GuestImageError(RuntimeError):
    """The kernel or initramfs could not be prepared."""


@dataclass(frozen=True)
class Kernel:
    package: str
    version: str
    root: Path  # kernel/<package>_<version>

    @property
    def vmlinuz(self) -> Path:
        return self.root / "vmlinuz"

    @property
    def modules_dir(self) -> Path:
        return self.root / "modules"

    def module_order(self) -> list[str]:
        return (self.root / "modules.order").read_text().split()


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


# --------------------------------------------------------------------------- kernel
def current_kernel_package() -> tuple[str, str]:
    """(package, version) of the stock kernel that ``linux-image-amd64`` depends on."""
    res = _run(["apt-cache", "depends", "linux-image-amd64"])
    names = re.findall(r"^\s*Depends:\s*(linux-image-\S+)", res.stdout, re.M)
    names = [n for n in names if not n.endswith("-unsigned")] or names
    if res.returncode != 0 or not names:
        raise GuestImageError(
            "apt-cache depends linux-image-amd64 gave no kernel package: "
            + (res.stderr.strip() or res.stdout.strip() or f"exit {res.returncode}")
        )
    pkg = names[0]
    res = _run(["apt-cache", "show", "--no-all-versions", pkg])
    m = re.search(r"^Version:\s*(\S+)", res.stdout, re.M)
    if res.returncode != 0 or not m:
        raise GuestImageError(f"apt-cache show {pkg} failed: {res.stderr.strip()}")
    return pkg, m.group(1)


def cached_kernels(cache: Path) -> list[Kernel]:
    out = []
    for d in sorted((cache / "kernel").glob("*_*"), key=lambda p: p.stat().st_mtime):
        if (d / "complete").exists():
            pkg, _, ver = d.name.partition("_")
            out.append(Kernel(pkg, ver, d))
    return out


def _safe(version: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+~-]", "_", version)


def _module_name(path: str) -> str:
    base = os.path.basename(path)
    base = re.sub(r"\.ko(\.(xz|zst|gz))?$", "", base)
    return base.replace("-", "_")


def _module_depends(path: Path) -> list[str]:
    res = _run(["modinfo", "-F", "depends", str(path)]) if shutil.which("modinfo") else None
    if res is not None and res.returncode == 0:
        text = res.stdout.strip()
    else:  # fall back to reading the .modinfo strings ourselves (uncompressed .ko only)
        data = _read_module(path)
        m = re.search(rb"\x00depends=([^\x00]*)\x00", data)
        text = m.group(1).decode() if m else ""
    return [d.replace("-", "_") for d in text.split(",") if d.strip()]


def _read_module(path: Path) -> bytes:
    name = str(path)
    if name.endswith(".xz"):
        return lzma.decompress(path.read_bytes())
    if name.endswith(".gz"):
        return gzip.decompress(path.read_bytes())
    if name.endswith(".zst"):
        res = subprocess.run(["zstd", "-dc", name], capture_output=True, check=True)
        return res.stdout
    return path.read_bytes()


def _resolve_modules(modroot: Path) -> list[tuple[str, Path]]:
    """Wanted modules plus dependencies, dependencies first, as (name, path)."""
    index: dict[str, Path] = {}
    for p in glob.glob(str(modroot / "kernel" / "**" / "*.ko*"), recursive=True):
        index[_module_name(p)] = Path(p)
    builtin = set()
    bfile = modroot / "modules.builtin"
    if bfile.exists():
        builtin = {_module_name(line.strip()) for line in bfile.read_text().splitlines() if line.strip()}

    order: list[tuple[str, Path]] = []
    state: dict[str, str] = {}

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if state.get(name) == "done":
            return
        if state.get(name) == "visiting":
            raise GuestImageError(f"module dependency cycle: {' -> '.join(chain + (name,))}")
        if name not in index:
            if name in builtin:
                state[name] = "done"
                return
            raise GuestImageError(f"kernel module {name} not found under {modroot}")
        state[name] = "visiting"
        for dep in _module_depends(index[name]):
            visit(dep, chain + (name,))
        state[name] = "done"
        order.append((name, index[name]))

    for want in WANTED_MODULES:
        visit(want, ())
    return order


def fetch_kernel(cache: Path, package: str, version: str, log) -> Kernel:
    """Download + unpack the kernel .deb, keep vmlinuz and the needed modules only."""
    dest = cache / "kernel" / f"{package}_{_safe(version)}"
    if (dest / "complete").exists():
        return Kernel(package, version, dest)
    (cache / "kernel").mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="kfetch-", dir=cache) as tmp:
        tmp = Path(tmp)
        log(f"apt-get download {package}={version}")
        res = _run(["apt-get", "download", f"{package}={version}"], cwd=tmp)
        debs = list(tmp.glob("*.deb"))
        if res.returncode != 0 or not debs:
            raise GuestImageError(
                f"apt-get download {package} failed: {res.stderr.strip()[-500:]}"
            )
        unpack = tmp / "x"
        res = _run(["dpkg", "-x", str(debs[0]), str(unpack)])
        if res.returncode != 0:
            raise GuestImageError(f"dpkg -x failed: {res.stderr.strip()[-500:]}")
        vmlinuz = sorted(unpack.glob("boot/vmlinuz-*"))
        modroots = sorted(glob.glob(str(unpack / "lib/modules/*"))) + sorted(
            glob.glob(str(unpack / "usr/lib/modules/*"))
        )
        if not vmlinuz or not modroots:
            raise GuestImageError(f"{debs[0].name} has no boot/vmlinuz-* or lib/modules/*")
        mods = _resolve_modules(Path(modroots[0]))

        stage = tmp / "kernel"
        (stage / "modules").mkdir(parents=True)
        shutil.copyfile(vmlinuz[0], stage / "vmlinuz")
        names = []
        for i, (name, path) in enumerate(mods):
            fname = f"{i:02d}-{name}.ko"  # uncompressed: busybox insmod cannot unpack
            (stage / "modules" / fname).write_bytes(_read_module(path))
            names.append(fname)
        (stage / "modules.order").write_text("\n".join(names) + "\n")
        (stage / "kernel-release").write_text(os.path.basename(modroots[0]) + "\n")
        (stage / "complete").write_text(f"{package} {version}\n")
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(stage, dest)
    for old in (cache / "kernel").iterdir():  # keep only the current kernel
        if old != dest and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    return Kernel(package, version, dest)


# ------------------------------------------------------------------------ initramfs
class _Cpio:
    """Minimal writer for the 'newc' cpio format the kernel unpacks."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev=(0, 0), nlink=1) -> None:
        nameb = name.encode() + b"\0"
        fields = [self.ino, mode, 0, 0, nlink, 0, len(data), 0, 0, rdev[0], rdev[1], len(nameb), 0]
        self.ino += 1
        hdr = b"070701" + b"".join(b"%08X" % f for f in fields)
        self.buf.write(hdr + nameb)
        self.buf.write(b"\0" * (-(len(hdr) + len(nameb)) % 4))
        self.buf.write(data)
        self.buf.write(b"\0" * (-len(data) % 4))

    def dir(self, name: str) -> None:
        self._entry(name, stat.S_IFDIR | 0o755, nlink=2)

    def file(self, name: str, data: bytes, perm: int = 0o644) -> None:
        self._entry(name, stat.S_IFREG | perm, data)

    def chardev(self, name: str, major: int, minor: int, perm: int = 0o600) -> None:
        self._entry(name, stat.S_IFCHR | perm, rdev=(major, minor))

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        return self.buf.getvalue()


def _is_static_elf(path: Path) -> bool:
    data = path.read_bytes()[:65536]
    if data[:4] != b"\x7fELF" or data[4] != 2:  # 64-bit only
        return False
    phoff = int.from_bytes(data[0x20:0x28], "little")
    phentsize = int.from_bytes(data[0x36:0x38], "little")
    phnum = int.from_bytes(data[0x38:0x3A], "little")
    for i in range(phnum):
        off = phoff + i * phentsize
        if int.from_bytes(data[off : off + 4], "little") == 3:  # PT_INTERP
            return False
    return True


def build_initramfs(cache: Path, kernel: Kernel, busybox: Path = Path("/bin/busybox")) -> Path:
    if not busybox.exists() or not _is_static_elf(busybox):
        raise GuestImageError(f"{busybox} is missing or not statically linked (busybox-static)")
    init = INIT_SCRIPT.read_bytes()
    bb = busybox.read_bytes()
    h = hashlib.sha256(init + bb + kernel.root.name.encode() + (kernel.root / "modules.order").read_bytes())
    out = cache / f"initrd-{h.hexdigest()[:16]}.gz"
    if out.exists():
        return out
    cpio = _Cpio()
    for d in ("bin", "dev", "proc", "sys", "newroot", "tmp", "lib", "lib/modules"):
        cpio.dir(d)
    cpio.chardev("dev/console", 5, 1)
    cpio.chardev("dev/null", 1, 3, 0o666)
    cpio.file("bin/busybox", bb, 0o755)
    cpio.file("init", init, 0o755)
    order = kernel.module_order()
    cpio.file("modules.order", ("\n".join(order) + "\n").encode())
    for name in order:
        cpio.file(f"lib/modules/{name}", (kernel.modules_dir / name).read_bytes())
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(gzip.compress(cpio.finish(), compresslevel=6, mtime=0))
    os.replace(tmp, out)
    for old in cache.glob("initrd-*.gz"):
        if old != out:
            old.unlink(missing_ok=True)
    return out
