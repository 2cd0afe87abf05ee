"""Tests of scripts/check-system-packages (run by scripts/test with
`python3 -m unittest`): the parsers on canned input, and the check itself on
this Debian machine against the real PACKAGES of scripts/test."""

import importlib.machinery
import importlib.util
import os
import re
import subprocess
import tempfile
import unittest
from unittest import mock

HERE = os.path.dirname(os.path.abspath(__file__))


def load_check():
    path = os.path.join(HERE, "check-system-packages")
    loader = importlib.machinery.SourceFileLoader("check_system_packages", path)
    spec = importlib.util.spec_from_loader(loader.name, loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


check = load_check()


def packages_of_scripts_test():
    with open(os.path.join(HERE, "test")) as f:
        text = f.read()
    return re.search(r"^PACKAGES=\(([^)]*)\)", text, re.M).group(1).split()


def on_debian():
    return subprocess.run(["sh", "-c", "command -v apt-cache && command -v dpkg"],
                          capture_output=True).returncode == 0


class Parsers(unittest.TestCase):
    def test_pc_requires_drops_versions_and_reads_both_fields(self):
        with tempfile.NamedTemporaryFile("w", suffix=".pc", delete=False) as f:
            f.write("Name: x\nRequires: glib-2.0 >= 2.52, gobject-2.0, gio-2.0\n"
                    "Requires.private: libxml-2.0, zlib libusb-1.0\n"
                    "Libs: -lx\n")
        try:
            self.assertEqual(
                check.pc_requires(f.name),
                ["glib-2.0", "gobject-2.0", "gio-2.0", "libxml-2.0", "zlib", "libusb-1.0"],
            )
        finally:
            os.unlink(f.name)

    def test_closure_takes_first_alternative_providers_and_stops_at_present(self):
        canned = {
            "app": ["  Depends: lib-a", " |Depends: alt-1", "  Depends: alt-2",
                    "  Depends: <virtual-x>", "    provider-x", "  PreDepends: base-pkg"],
            "lib-a": ["  Depends: lib-b"],
            "lib-b": [],
            "alt-1": [],
            "provider-x": [],
            "base-pkg": ["  Depends: never-reached"],
        }

        def fake_run(args, **_):
            out = []
            for name in args:
                if name in canned:
                    out.append(name)
                    out += canned[name]
            return subprocess.CompletedProcess(args, 0, "\n".join(out) + "\n", "")

        with mock.patch.object(check, "run", fake_run), \
                mock.patch.dict(check._DEPENDS_CACHE, clear=True):
            closure = check.dependency_closure(["app"], present={"base-pkg"})
        self.assertEqual(closure, {"app", "lib-a", "lib-b", "alt-1", "provider-x"})

    def test_closure_prefers_an_alternative_already_present(self):
        canned = {"app": [" |Depends: alt-1", "  Depends: alt-2"], "alt-1": [], "alt-2": []}

        def fake_run(args, **_):
            out = []
            for name in args:
                if name in canned:
                    out += [name] + canned[name]
            return subprocess.CompletedProcess(args, 0, "\n".join(out) + "\n", "")

        with mock.patch.object(check, "run", fake_run), \
                mock.patch.dict(check._DEPENDS_CACHE, clear=True):
            self.assertEqual(check.dependency_closure(["app"], present={"alt-2"}), {"app"})


@unittest.skipUnless(on_debian(), "needs apt-cache and dpkg")
class TheRealList(unittest.TestCase):
    """The list in scripts/test passes; without any one of its entries that a
    new machine lacks, the check fails and names that package (or the one
    of its dependencies that provides a row: libclang-dev brings
    libclang-14-dev, which owns libclang.so)."""

    def test_the_list_passes(self):
        self.assertEqual(check.before_install(packages_of_scripts_test()), [])

    def test_each_entry_is_needed_and_named_when_missing(self):
        packages = packages_of_scripts_test()
        base = check.new_machine_packages()
        needed = [p for p in packages if p not in base]
        self.assertIn("libusb-1.0-0-dev", needed)
        for removed in needed:
            with self.subTest(removed=removed):
                problems = check.before_install([p for p in packages if p != removed])
                brings = check.dependency_closure([removed], base)
                named = {m.group(1) for p in problems
                         for m in [re.search(r"does not install (\S+) ", p)] if m}
                self.assertTrue(named, f"without {removed}: {problems}")
                self.assertLessEqual(named, brings, f"without {removed}: {problems}")

    def test_an_entry_nothing_needs_is_refused(self):
        problems = check.before_install(packages_of_scripts_test() + ["aravis-tools"])
        self.assertTrue(any("installs aravis-tools, which no row" in p for p in problems),
                        problems)

    def test_a_program_the_tests_run_needs_a_row(self):
        with mock.patch.object(check, "programs_in_tests",
                               return_value={"socat": "tests/x.rs"}):
            problems = check.before_install(packages_of_scripts_test())
        self.assertTrue(any("tests/x.rs runs `socat`" in p for p in problems), problems)


if __name__ == "__main__":
    unittest.main()
