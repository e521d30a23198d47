"""The command line and its glue: `simvodis-data` and `python -m simvodis_data.pipeline.cli`.

main.py      the commands (typer); each imports its stage only when it runs, so --help stays fast
common.py    what every command shares: -h, and an input error as one line and exit code 2
ingest.py    `ingest DATASET`, one command per adapter with the adapter's own options
options.py   typer options built from declared ones (core/options.py): train's, ingest's and infer's flags
training.py  `train`: a mix streamed into the trainer, the run folder's run.json
inspect.py   `inspect`: the table and preview.png
qa_page.py   `inspect --html`: the page, a store's part and its geometric self-check; qa_mix.py a mix's part;
             html_kit.py the HTML, PNG and SVG pieces both use
evaluate.py  `eval depth | pose | trajectory | table`, over pipeline/evaluate
demo.py      `demo`: the whole pipeline on a generated sequence
"""
from .main import main

__all__ = ["main"]
