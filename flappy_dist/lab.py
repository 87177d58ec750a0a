"""Hosts and disks made on this machine for tests and ``flappy-dist chaos --hosts netns``: a
network namespace per host, each joined by a veth pair to one bridge (in a namespace of its
own, the switch), so that links can be cut (``ip link set down``) or slowed (``tc tbf``); and a
small tmpfs of its own for a folder, so that it can fill up. Needs root and iproute2 (and
``mount`` for a disk); everything made is removed by ``close()``.

This process itself can join the bridge too (``join=True``): it then reaches the hosts by
their addresses, over a link of its own (``ROOT``), which a fault may cut like any other.
"""

import os
import pathlib
import shutil
import subprocess

SUBNET = "10.253.{}.{}"
ROOT = "root"  # the name of this process's own link to the bridge, with join=True
JOINED_HOST = 254  # this process's address on the bridge: 10.253.<net>.254


class LabError(RuntimeError):
    """What a lab needs and this machine lacks, or a command of iproute2 that failed."""


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise LabError(f"`{' '.join(argv)}` failed: {done.stderr.strip() or done.returncode}")
    return done


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return _run("ip", *args, check=check)


def missing() -> str:
    """Why network namespaces cannot be made here ("": they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (run it as root, or leave out --hosts netns)"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "network namespaces need iproute2 (`ip`, `tc`): apt-get install iproute2"
    probe = f"fdprobe{os.getpid()}"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` failed here: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return ""


def netns_prefix(netns: str) -> list[str]:
    """The argv prefix that runs a program in network namespace ``netns``."""
    return ["ip", "netns", "exec", netns]


class Hosts:
    """Namespaces ``<tag>-<host>`` with eth0 at 10.253.<net>.<i>, and ``<tag>-sw`` with br0."""

    def __init__(self, tag: str, hosts, net: int, join: bool = False):
        self.tag, self.net = tag, net
        self.switch = f"{tag}-sw"
        self.namespaces: list[str] = []
        self.address: dict[str, str] = {}
        self.port_of: dict[str, str] = {}  # host -> the switch's side of its link
        self._root_link = None
        try:
            self._add_namespace(self.switch)
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            ip("-n", self.switch, "link", "set", "br0", "up")
            for i, host in enumerate(hosts, start=1):
                ns = self.ns(host)
                self._add_namespace(ns)
                self._link(host, i, "eth0", ["netns", ns])
                ip("-n", ns, "addr", "add", f"{self.address[host]}/24", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
                ip("-n", ns, "link", "set", "lo", "up")
            if join:
                self._root_link = f"{tag}-c"[:15]
                self._link(ROOT, JOINED_HOST, self._root_link, ["netns", str(os.getpid())])
                ip("addr", "add", f"{self.address[ROOT]}/24", "dev", self._root_link)
                ip("link", "set", self._root_link, "up")
        except BaseException:
            self.close()
            raise

    def _add_namespace(self, ns: str) -> None:
        ip("netns", "add", ns)
        self.namespaces.append(ns)

    def _link(self, host: str, i: int, name: str, where: list[str]) -> None:
        """A veth pair: ``name`` on the host's side (in ``where``), p<i> on the switch's."""
        port = f"p{i}"
        ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", name, *where)
        ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
        self.address[host] = SUBNET.format(self.net, i)
        self.port_of[host] = port

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def prefix(self, host: str) -> list[str]:
        """The argv prefix that runs a program on ``host``."""
        return netns_prefix(self.ns(host))

    def run(self, host: str, args: list[str], log) -> subprocess.Popen:
        return subprocess.Popen(self.prefix(host) + args, stdout=log, stderr=subprocess.STDOUT)

    def link(self, host: str, state: str) -> None:
        """``host``'s link ``up`` or ``down`` (at the switch: the host sees its carrier go)."""
        ip("-n", self.switch, "link", "set", self.port_of[host], state)

    def slow(self, host: str, rate: str | None) -> None:
        """``host``'s link limited to ``rate`` (tc tbf, e.g. "1mbit") both ways; None: not."""
        ends = [(["-n", self.switch], self.port_of[host])]  # towards the host
        ends.append((["-n", self.ns(host)], "eth0") if host != ROOT else ([], self._root_link))
        for where, dev in ends:
            if rate is None:
                _run("tc", *where, "qdisc", "del", "dev", dev, "root", check=False)
            else:
                tbf = ["tbf", "rate", rate, "burst", "32kbit", "latency", "400ms"]
                _run("tc", *where, "qdisc", "replace", "dev", dev, "root", *tbf)

    def close(self) -> None:
        if self._root_link is not None:
            ip("link", "del", self._root_link, check=False)
        for ns in reversed(self.namespaces):
            ip("netns", "del", ns, check=False)
        self.namespaces = []


class SmallDisk:
    """A tmpfs of ``megabytes`` MB mounted on ``folder`` (made if need be): a disk that fills."""

    FILLER = ".filler"

    def __init__(self, folder, megabytes: int):
        self.folder = pathlib.Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if shutil.which("mount") is None or os.geteuid() != 0:
            raise LabError("a small disk of its own needs root and `mount`")
        _run("mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(self.folder))
        self.mounted = True

    def fill(self) -> int:
        """Fill what is free with a file of zeros; the bytes it took."""
        written = 0
        block = bytes(1 << 16)
        with open(self.folder / self.FILLER, "ab", buffering=0) as out:
            try:
                while True:
                    written += out.write(block)
            except OSError:  # no space left: what was wanted
                pass
        return written

    def free(self) -> None:
        (self.folder / self.FILLER).unlink(missing_ok=True)

    def close(self) -> None:
        if self.mounted:
            _run("umount", "-l", str(self.folder), check=False)
            self.mounted = False
