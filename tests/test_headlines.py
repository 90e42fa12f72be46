"""The headline tables of README.md and RESULTS.md are what scripts/headlines.py makes of the
kept champions' stored held-out reports, and --check tells a report that still holds from one
that does not."""

import json
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import evaluate as evaluate_script  # noqa: E402
import headlines  # noqa: E402


@pytest.mark.parametrize("document", headlines.DOCUMENTS)
def test_the_documents_headline_table_is_the_stored_reports(document):
    # No simulation: the table is read off docs/<name>/heldout-5s.json.
    text = (ROOT / document).read_text()
    assert headlines.stored_table(text) == headlines.table(headlines.kept_reports()), (
        f"{document}'s headline table is not the stored reports': run python scripts/headlines.py --write")


def test_every_kept_champion_is_a_directory_with_a_champion():
    for name in headlines.KEPT:
        if (ROOT / "docs" / name).exists():
            assert (ROOT / "docs" / name / "champion.json").exists(), name


def test_every_kept_report_is_of_its_champion_alone_so_check_can_fly_it():
    # --check flies a report's evaluation again, which it cannot for one made with --against
    # (several champions): those are kept beside it, as against.json.
    for path in headlines.kept_reports():
        policies = set(json.loads(path.read_text())["policies"])
        assert policies <= {"champion", "still", "interceptor", "random"}, (path, policies)


def test_check_says_match_and_mismatch(tmp_path, capsys):
    stored = tmp_path / "tiny" / "heldout-5s.json"
    assert evaluate_script.main(["--checkpoint", "docs/champion-2c", "--flights", "4",
                                 "--episode-steps", "240", "--random-genomes", "1", "--quiet",
                                 "--json", str(stored)]) == 0
    capsys.readouterr()
    assert headlines.main(["--check", "--quiet", "--reports", str(stored)]) == 0
    out = capsys.readouterr().out
    assert f"{stored}: match" in out
    assert f"| `{stored.parent}` |" in out     # the table of the report is printed first

    report = json.loads(stored.read_text())
    champion = report["policies"]["champion"]
    n = champion["flights"]
    assert n > 0
    # One flight moved from the neutral wall to the target wall: the counts no longer match.
    champion["outcomes"]["target_wall"] += 1 / n
    champion["outcomes"]["neutral_wall"] -= 1 / n
    altered = tmp_path / "altered" / "heldout-5s.json"
    altered.parent.mkdir()
    altered.write_text(json.dumps(report))
    assert headlines.main(["--check", "--quiet", "--reports", str(altered)]) == 1
    out = capsys.readouterr().out
    assert f"{altered}: MISMATCH" in out and "champion target_wall" in out


def test_bad_reports_are_one_line(tmp_path, capsys):
    garbled = tmp_path / "x.json"
    garbled.write_text("{")
    assert headlines.main(["--reports", str(garbled)]) == 2
    assert "damaged" in capsys.readouterr().err
    assert headlines.main(["--reports", str(tmp_path / "none.json")]) == 2
