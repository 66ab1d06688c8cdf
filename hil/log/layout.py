"""The Foxglove layout shipped for session logs and the live view (``hil/log/layouts/``).

Built with ``foxglove-sdk``'s layout classes from the log's own topics and fields, and written
by ``python -m hil.log.layout`` (a test checks the shipped file is what this module makes).
Panels: the 3-D view of the reference, measured and true TCP (frame ``world``); the position
error e = x_r − x̂ per axis (m); the ILC input u per joint (rad); the path speed λ̇; the
drives' CiA 402 states; and the events log.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: Where the shipped layout lives.
SHIPPED = Path(__file__).resolve().parent / "layouts" / "session.json"

_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def message_paths() -> list[str]:
    """Every message path the layout plots, for checking against the log's fields."""
    return ([f"/hil/cycle.e[{i}]" for i in range(3)] + [f"/hil/cycle.u[{j}]" for j in range(6)]
            + ["/hil/cycle.lam_dot"] + [f"/drives/status{{node=={n}}}.state"
                                         for n in range(1, 7)])


def build() -> str:
    """The layout as JSON text."""
    import foxglove.layouts as fl

    paths = message_paths()

    def plot(title: str, values: list[str], labels: list[str], unit: str) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab, color=c)
                   for v, lab, c in zip(values, labels, _COLORS, strict=False)],
            show_legend=True, y_axis_label=unit))

    three_d = fl.ThreeDeePanel(title="TCP: reference, tracker, truth", config=fl.ThreeDeeConfig(
        fixed_frame="world", follow_tf="world", topics={
            "/viz/reference": fl.BaseRendererPoseTopicSettings(visible=True, color="#ffffff"),
            "/viz/measured": fl.BaseRendererPoseTopicSettings(visible=True, color="#ff7f0e"),
            "/viz/truth": fl.BaseRendererPoseTopicSettings(visible=True, color="#2ca02c")}))
    error = plot("position error x_r − x̂ (tracker)", paths[0:3], ["e_x", "e_y", "e_z"], "m")
    ilc = plot("ILC input u", paths[3:9], [f"J{j + 1}" for j in range(6)], "rad")
    speed = plot("path speed λ̇", paths[9:10], ["λ̇"], "trials/s")
    states = fl.StateTransitionsPanel(title="drives (CiA 402 state)",
                                      config=fl.StateTransitionsConfig(paths=[
                                          fl.StateTransitionsSeries(value=p, label=f"node {n}")
                                          for n, p in enumerate(paths[10:], start=1)]))
    events = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/hil/events"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=error), fl.SplitItem(content=ilc),
        fl.SplitItem(proportion=0.6, content=speed)])
    top = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=three_d), fl.SplitItem(content=right)])
    bottom = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=states), fl.SplitItem(content=events)])
    layout = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=top), fl.SplitItem(content=bottom)]))
    return str(layout.to_json())


def main() -> int:
    SHIPPED.parent.mkdir(exist_ok=True)
    SHIPPED.write_text(build() + "\n")
    print(f"wrote {SHIPPED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
