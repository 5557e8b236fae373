import argparse

from services.common.commands import add_command


def test_a_command_runs_its_handler_with_its_own_flags():
    parser = argparse.ArgumentParser(prog="pf")
    sub = parser.add_subparsers(dest="command")
    seen = []
    cmd = add_command(sub, "greet", lambda args: seen.append(args.name) or 3, help="say hello",
                      description="Say hello to NAME.")
    cmd.add_argument("name")
    args = parser.parse_args(["greet", "world"])
    assert args.func(args) == 3 and seen == ["world"]
    assert cmd.description == "Say hello to NAME."
    assert "say hello" in parser.format_help()


def test_every_pf_command_has_a_handler():
    from services.cli import build_parser

    def leaves(p: argparse.ArgumentParser, path: tuple[str, ...]):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if p._defaults.get("func") is not None or not subs:
            yield path, p
        for a in subs:
            for name, child in a.choices.items():
                yield from leaves(child, path + (name,))

    found = list(leaves(build_parser(), ()))
    assert len(found) > 30
    for path, p in found:
        if path:
            assert callable(p._defaults.get("func")), f"pf {' '.join(path)} has no handler"
