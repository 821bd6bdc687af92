"""The viewer files shipped in ``config/``: a Foxglove layout, and where the RViz2 one lies.

``config/foxglove_layout.json`` is built here with foxglove-sdk's layout types
(``foxglove.layouts``), so the topics it shows are this package's names: a 3D panel on the
design server's recorded rollout (``~/rollout/particles`` cloud, ``~/rollout/markers`` scene)
and the simulators' live states, looking down on the x-y plane of frame ``world``; a plot
panel of the run's best and batch-mean energy per batch (``~/energies``). Regenerate it with
``python -m diffdesign_ros.viewers`` after a topic changes (a test checks it is current).

``config/diffdesign.rviz`` is RViz2's own format, written by hand: the same topics as
PointCloud2 and MarkerArray displays, fixed frame ``world``, a top-down orthographic view.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdesign_ros.bags.recorder import DEFAULT_TOPICS, ROLLOUT_FRAME, ROLLOUT_TOPICS

CONFIG = Path(__file__).resolve().parent.parent / 'config'
FOXGLOVE_LAYOUT = CONFIG / 'foxglove_layout.json'
RVIZ_CONFIG = CONFIG / 'diffdesign.rviz'
#: The live topics of the first simulator (pool members: ``/simulator_<k>/simulator/...``).
LIVE_TOPICS = {'particles': '/simulator/particles', 'markers': '/simulator/markers'}
WATER = '#1f77b4'


def foxglove_layout() -> str:
    """Return the Foxglove layout JSON (3D panel of the rollouts, plot of the energies)."""
    import foxglove.layouts as fl  # noqa: PLC0415

    def cloud(visible: bool):
        return fl.BaseRendererPointCloudTopicSettings(
            visible=visible, point_size=4.0, color_mode='flat', flat_color=WATER)

    topics = {
        ROLLOUT_TOPICS['rollout_particles']: cloud(True),
        ROLLOUT_TOPICS['rollout_markers']: fl.BaseRendererRosMarkerTopicSettings(visible=True),
        LIVE_TOPICS['particles']: cloud(False),
        LIVE_TOPICS['markers']: fl.BaseRendererRosMarkerTopicSettings(visible=False),
    }
    scene = fl.ThreeDeePanel(title='best design: rollout', config=fl.ThreeDeeConfig(
        follow_tf=ROLLOUT_FRAME, topics=topics,
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=1.6,
                                            target=(0.5, 0.5, 0.0), phi=0.0)))
    energies = DEFAULT_TOPICS['energies']
    plot = fl.PlotPanel(title='energy per batch', config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f'{energies}.best_energy', label='best so far'),
               fl.PlotSeries(value=f'{energies}.mean_energy', label='batch mean')],
        x_axis_val='timestamp', show_legend=True, y_axis_label='energy (lower is better)'))
    layout = fl.Layout(content=fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=2, content=scene), fl.SplitItem(proportion=1, content=plot)]))
    return json.dumps(json.loads(layout.to_json()), indent=2, sort_keys=True) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Write ``config/foxglove_layout.json`` (or the path given)."""
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else FOXGLOVE_LAYOUT
    path.write_text(foxglove_layout())
    print('wrote', path)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
