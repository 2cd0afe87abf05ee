"""Tests of scripts/check-import-cycles (run by scripts/test): the path
resolution and the circle search on small module trees."""

import importlib.machinery
import importlib.util
import os
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
loader = importlib.machinery.SourceFileLoader(
    "check_import_cycles", os.path.join(HERE, "check-import-cycles"))
spec = importlib.util.spec_from_loader(loader.name, loader)
check = importlib.util.module_from_spec(spec)
loader.exec_module(check)

MODULES = {("a",), ("b",), ("b", "inner"), ("c",)}


def refs(module, text):
    return check.references(module, check.strip_comments_and_tests(text), MODULES)


class References(unittest.TestCase):
    def test_use_groups_crate_super_and_child_paths(self):
        self.assertEqual(refs(("a",), "use crate::{b::inner::X, c};"),
                         {("b", "inner"), ("c",)})
        self.assertEqual(refs(("b", "inner"), "fn f() { super::super::a::g() }"), {("a",)})
        self.assertEqual(refs(("b",), "mod inner;\nfn f() -> inner::T { todo!() }"),
                         {("b", "inner")})

    def test_reexports_of_children_comments_strings_and_tests_are_not_imports(self):
        text = ('mod inner;\npub use inner::T;\n// crate::a::x\nconst S: &str = "crate::c::y";\n'
                '#[cfg(test)]\nmod tests {\n    use crate::a::z;\n}\n')
        self.assertEqual(refs(("b",), text), set())


class Circles(unittest.TestCase):
    def test_a_circle_is_found_and_a_chain_is_not(self):
        chain = {("a",): {("b",)}, ("b",): {("c",)}, ("c",): set()}
        self.assertEqual(check.cycles(chain), [])
        loop = {("a",): {("b",)}, ("b",): {("c",)}, ("c",): {("a",)}}
        (component,) = check.cycles(loop)
        self.assertEqual(set(component), {("a",), ("b",), ("c",)})
        self.assertEqual(check.a_circle(loop, component), [("a",), ("b",), ("c",), ("a",)])


if __name__ == "__main__":
    unittest.main()
