"""`python -m darswin_jax.data` (data/__main__.py): generate and info."""


def test_cli_generate_and_info(tmp_path, capsys):
    import json

    from darswin_jax.data.__main__ import main

    assert main(["generate", "--count", "4", "--height", "8", "--cache", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["panoramas"] == 4 and len(list((tmp_path / "procedural").rglob("*.npy"))) == 8
    assert main(["info", "--count", "4", "--height", "8", "--cache", str(tmp_path)]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["train"] + info["test"] == 4
