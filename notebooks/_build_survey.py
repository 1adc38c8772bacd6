"""Build notebook 25 (survey of the real clips, issue 4 acceptance 3) as nbformat-4 JSON
without outputs.

    .venv/bin/python notebooks/_build_survey.py
"""
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

nb = new_notebook()
nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nb.metadata["language_info"] = {"name": "python"}
params = new_code_cell('''videos_dir: str = ""            # folder of real clips; "" = ../shared/data/videos
backends: list = ["mog2", "ssd-mobilenet-coco"]   # detection backends to run ("yolo" needs yolo_weights)
tracker: str = "deepsort"          # tracking backend
max_frames: int = 0                # 0 = whole clips; > 0 = only the first frames (quick look)
yolo_weights: str = ""             # a YOLO ONNX / .pt file for the "yolo" backend (never downloaded)
sheet_frames: int = 6              # frames per contact sheet''')
params.metadata["tags"] = ["parameters"]
nb.cells = [
    new_markdown_cell("""# 25 · Survey of the real clips

Real traffic video has no truth boxes. This notebook runs every detection backend with the
tracker on each real clip (`lib.survey.survey_clip`, the same `lib.detection` /
`lib.tracking` code as stages 20 and 30, default params) and reports what a reviewer can check
against the video: the number of confirmed tracks and their median duration, the share of
frames with at least one detection, next to what a person counts in the clip, plus a contact
sheet per clip and backend (boxes and track ids drawn on frames spread over the clip).

**Inputs:** the clips in `../shared/data/videos` (third-party data, never copied into the
repository; the notebook says so and stops when the folder is absent).
**Outputs:** none written (tables and figures in the notebook only).
`benchmarks/real_clips.py` prints the same table from the command line."""),
    params,
    new_code_cell('''import matplotlib.pyplot as plt
import pandas as pd
from IPython.display import Markdown, display

from lib import params as PR, survey, tracking as TR

P = PR.validate({"crossing": "survey"})
vids = survey.shared_videos(videos_dir or None)
clips = sorted(vids.glob("*.mp4")) if vids.is_dir() else []
run_backends = [b for b in backends if b != "yolo" or yolo_weights]
mf = int(max_frames) or None
display(Markdown(f"**{len(clips)}** clips in `{vids}`" if clips else
                 f"**skipped:** `{vids}` is not present (the shared real data is not on this machine)"))'''),
    new_code_cell('''rows, sheets = [], {}
for vp in clips:
    for b in run_backends:
        dp = dict(P["detection"], backend=b)
        if b == "yolo":
            dp["yolo"] = dict(dp["yolo"], weights=yolo_weights)
        row, det, tr = survey.survey_clip(vp, dp, dict(P["tracking"], backend=tracker), mf)
        rows.append(row)
        sheets[(vp.stem, b)] = TR.contact_sheet(vp, tr, n=sheet_frames, width=480)
table = pd.DataFrame(rows)
if len(table):
    display(table.round(2))'''),
    new_markdown_cell("""Read the table against the `person_count` column: a detector that finds vehicles in
nearly every frame but many more confirmed tracks than a person counts is fragmenting tracks or
detecting non-vehicles (foliage, parked cars flickering into the background model); very few
tracks and a low frame share mean it misses vehicles (the COCO SSD on a near top-down view)."""),
    new_code_cell('''for (clip, b), sheet in sheets.items():
    fig, ax = plt.subplots(figsize=(12, 12 * sheet.shape[0] / sheet.shape[1]))
    ax.imshow(sheet)
    ax.set_axis_off()
    ax.set_title(f"{clip} - {b} + {tracker}")
    plt.show()'''),
]
nbformat.write(nb, HERE / "25-survey-real-clips.ipynb")
print("written", HERE / "25-survey-real-clips.ipynb")
