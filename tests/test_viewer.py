"""textdreamer view: the HTML episode viewer, opened from file:// in headless Chromium (Debian's chromium
and chromium-driver through selenium; nothing downloads a browser)."""

from __future__ import annotations

import os
import re
import shutil

import pytest

from atdfixture import atd_and_baseline_runs, one_torch_thread
from textdreamer.agents.explain import step_details, trace_episode
from textdreamer.agents.policy import load_policy_agent
from textdreamer.cli import main
from textdreamer.viz.viewer import current_part, view_episodes, write_viewer

CHROMIUM = next((p for p in (shutil.which("chromium"), "/usr/bin/chromium") if p and os.access(p, os.X_OK)), None)
DRIVER = next((p for p in (shutil.which("chromedriver"), "/usr/bin/chromedriver") if p and os.access(p, os.X_OK)), None)
INSTR = "Walk through the kitchen and stop in the bathroom."


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """(viewer file, the first episode's trace decoded on its own): tiny brains, an ATD run trained 2
    iterations, the first val_unseen episodes with at least two decisions."""
    base = tmp_path_factory.mktemp("viewer")
    with one_torch_thread():
        root, atd, baseline = atd_and_baseline_runs(base)
        write_viewer(view_episodes(baseline, root, "R2R", "val_unseen", episodes=2), base / "baseline.html")
        views = view_episodes(atd, root, "R2R", "val_unseen", episodes=3)
        views = [v for v in views if len(v["steps"]) >= 2]
        assert views, "no traced episode has two decisions"
        agent = load_policy_agent(atd, root)
        try:
            episode = next(e for e in root.episodes("R2R", "val_unseen") if e.instr_id == views[0]["instr_id"])
            trace = trace_episode(agent, root, episode, dataset="R2R")
        finally:
            agent.brains.close()
    return write_viewer(views, base / "view.html"), trace, (root, atd)


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium driven by chromedriver; skipped where neither is installed."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install '.[test]')")
    if CHROMIUM is None or DRIVER is None:
        pytest.skip("no browser: apt-get install chromium chromium-driver (as .ci/run does)")
    os.environ.setdefault("SE_OFFLINE", "true")  # selenium manager must not fetch a browser or driver
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,900"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path=DRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def _shown(driver) -> dict:
    """What the page shows for its current decision."""
    by = pytest.importorskip("selenium.webdriver.common.by").By
    agent = driver.find_element(by.ID, "agent")
    rows = driver.find_elements(by.CSS_SELECTOR, "#details tr.detail")
    return {
        "vp": agent.get_attribute("data-vp"),
        "x": agent.get_attribute("cx"),
        "step": driver.find_element(by.ID, "step").get_attribute("value"),
        "stop": driver.find_element(by.ID, "stop-prob").text,
        "details": [
            (r.find_element(by.CSS_SELECTOR, ".what").text, r.find_element(by.CSS_SELECTOR, ".text").text) for r in rows
        ],
    }


def test_viewer_loads_offline_and_steps_through_the_trace(page, browser):
    out, trace, _ = page
    keys = pytest.importorskip("selenium.webdriver.common.keys").Keys
    by = pytest.importorskip("selenium.webdriver.common.by").By
    browser.get(out.resolve().as_uri())
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []
    s0, s1 = trace.steps[0], trace.steps[1]
    first = _shown(browser)
    assert first["vp"] == s0.viewpoint and first["step"] == "0" and first["stop"] == f"{s0.stop_prob:.3f}"
    assert first["details"] == [(w, " ".join(t.split())) for w, t in step_details(trace, s0)]
    browser.find_element(by.TAG_NAME, "body").send_keys(keys.ARROW_RIGHT)  # the arrow keys move the agent
    second = _shown(browser)
    assert second["step"] == "1" and second["vp"] == s1.viewpoint and second["stop"] == f"{s1.stop_prob:.3f}"
    assert second["details"] == [(w, " ".join(t.split())) for w, t in step_details(trace, s1)]
    assert second["vp"] != first["vp"] and second["x"] is not None
    last = len(trace.steps) - 1  # the slider jumps
    browser.execute_script(
        "const s = document.getElementById('step'); s.value = arguments[0]; s.dispatchEvent(new Event('input'));", last
    )
    assert _shown(browser)["vp"] == trace.steps[last].viewpoint
    probs = [float(td.text) for td in browser.find_elements(by.CSS_SELECTOR, "#actions tbody tr td:nth-child(2)")]
    assert probs and abs(sum(probs) - 1.0) < 0.01
    assert browser.find_elements(by.CSS_SELECTOR, "#attention rect"), "no SGCA attention drawn"
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []


def test_viewer_of_a_baseline_has_no_texts_and_switches_episodes(page, browser):
    """A policy without brains: no texts, no SGCA map; the episode menu redraws the page."""
    by = pytest.importorskip("selenium.webdriver.common.by").By
    select = pytest.importorskip("selenium.webdriver.support.ui").Select
    browser.get((page[0].parent / "baseline.html").resolve().as_uri())
    assert _shown(browser)["details"] == []
    assert "none at this step" in browser.find_element(by.ID, "attention-title").text
    menu = select(browser.find_element(by.ID, "episode"))
    assert len(menu.options) == 2
    menu.select_by_index(1)
    assert browser.find_element(by.ID, "title").text.startswith(menu.options[1].text.split(":")[0])
    assert [e for e in browser.get_log("browser") if e["level"] == "SEVERE"] == []


def test_viewer_file_is_self_contained(page):
    out, trace, _ = page
    text = out.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text), "an external resource"
    assert "<link" not in text and "@import" not in text and "fetch(" not in text
    assert set(re.findall(r"https?://[^\s\"'<>]+", text)) <= {"http://www.w3.org/2000/svg"}  # the SVG namespace
    assert trace.episode.instruction in text


def test_view_command_writes_episodes_and_a_typed_instruction(page, tmp_path, capsys):
    _, _, (root, atd) = page
    with one_torch_thread():
        out = tmp_path / "split.html"
        args = ["view", "--run", str(atd), "--root", str(root.path), "--split", "val_unseen", "--episodes", "2"]
        assert main([*args, "--out", str(out)]) == 0
        assert re.fullmatch(
            rf"wrote {re.escape(str(out))} \(2 episodes, \d+ decisions\)", capsys.readouterr().out.strip()
        )
        typed = tmp_path / "typed.html"
        args = ["view", "--run", str(atd), "--root", str(root.path), "--scan", "scanA", "--start", "a0"]
        assert main([*args, "--instruction", INSTR, "--out", str(typed)]) == 0
    assert INSTR in typed.read_text() and '"has_goal": false' in typed.read_text()
    assert main(["view", "--run", str(atd), "--root", str(root.path), "--instruction", INSTR, "--out", "x.html"]) == 2
    assert "give --scan and --start" in capsys.readouterr().err


def test_current_part_is_the_clause_the_state_text_names():
    instr = "Walk past the sofa, turn left into the kitchen and stop by the fridge."
    a, b = current_part(instr, "done: walk past the sofa; now: turn left into the kitchen; next landmark: fridge")
    assert instr[a:b] == "turn left into the kitchen"
    assert current_part(instr, "a wooden clock") is None and current_part(instr, None) is None
    a, b = current_part(instr, "done: nothing yet; now: walk past the sofa, turn left into the kitchen; next")
    assert instr[a:b] == "Walk past the sofa, turn left into the kitchen"  # two clauses it covers
