"""The dashboard's kinetics panel in real headless Chromium: Arrhenius plot and network coloured by committor."""

from __future__ import annotations

import math

import pytest

from svc_support import chromium_driver, find_chromium, serve_in_thread, wait_for

pytestmark = pytest.mark.browser

binary, driver_path = find_chromium()
if binary is None or driver_path is None:
    pytest.skip("headless Chromium tests need chromium and chromedriver (Debian: apt-get install chromium chromium-driver); "
                f"found chromium={binary}, chromedriver={driver_path}", allow_module_level=True)


# a kinetics answer takes 6 requests: longer waits than the other dashboard tests
KINETICS_TIMEOUT_S = 30.0


def test_kinetics_panel_draws_arrhenius_and_committor(app, runs, client, tmp_path):
    from selenium.webdriver.common.by import By

    rid = runs["paper2d"]
    with serve_in_thread(app) as base, chromium_driver() as d:
        d.get(f"{base}/?run={rid}")
        points = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#arrhenius circle.kin-mfpt"), KINETICS_TIMEOUT_S, what="Arrhenius points")
        assert len(points) == 6 and len(d.find_elements(By.CSS_SELECTOR, "#arrhenius circle.kin-rate")) == 6
        source, target = d.find_element(By.ID, "kin-from").get_attribute("value"), d.find_element(By.ID, "kin-to").get_attribute("value")
        temperatures = [float(p.get_attribute("data-temperature")) for p in points]
        # each point is the route's answer at its temperature (the same numbers as the CLI)
        for p, T in zip(points, temperatures):
            answer = client.get(f"/runs/{rid}/kinetics", params={"temperature": T, "from": source, "to": target}).json()
            assert float(p.get_attribute("data-value")) == pytest.approx(answer["ln_mfpt"] / math.log(10), rel=1e-12)
        assert temperatures == sorted(temperatures, reverse=True)  # 1/T increasing left to right
        # MFPT grows as T falls (Arrhenius), the rate falls
        values = [float(p.get_attribute("data-value")) for p in points]
        assert values == sorted(values)
        hot = client.get(f"/runs/{rid}/kinetics", params={"temperature": temperatures[0], "from": source, "to": target}).json()
        nodes = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#network circle[data-committor]"), KINETICS_TIMEOUT_S, what="committor colours")
        shown = {int(n.get_attribute("data-minimum")): float(n.get_attribute("data-committor")) for n in nodes}
        assert shown and all(shown[m] == pytest.approx(hot["committor"][str(m)], abs=1e-12) for m in shown)
        assert shown[int(source)] == 0.0 and shown[int(target)] == 1.0
        # another model on request
        d.find_element(By.CSS_SELECTOR, "#kin-model option[value=overdamped]").click()
        d.find_element(By.ID, "kin-run").click()
        wait_for(lambda: "overdamped" in d.find_element(By.ID, "kin-info").text, KINETICS_TIMEOUT_S, what="the overdamped answer")
        d.save_screenshot(str(tmp_path / "kinetics_panel.png"))
        assert [e for e in d.get_log("browser") if e["level"] in ("SEVERE", "ERROR")] == []
