"""``regula comfort ...``: train the default comfort model, and run the model comparison.

The lead mounts this Typer sub-app under the main CLI (``app.add_typer(cli_comfort.app,
name="comfort")``). The default model directory is ``$REGULA_MODEL_DIR`` or ``./data/models``;
the comfort artifact lives in its ``comfort/`` sub-directory.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(
    help="Thermal comfort model: train the default GBDT artifact, compare regressors on RP-884.",
    no_args_is_help=True,
)
console = Console(stderr=True)


def default_model_dir() -> Path:
    return Path(os.environ.get("REGULA_MODEL_DIR") or "./data/models")


@app.command()
def train(
    model_dir: Optional[Path] = typer.Option(
        None, "--model-dir",
        help="Model directory (default: $REGULA_MODEL_DIR or ./data/models); writes DIR/comfort.",
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed (model and CV split)."),
    cv_folds: int = typer.Option(
        10, "--cv-folds", help="Folds of the CV score stored in the metadata (0: skip)."
    ),
) -> None:
    """Train the default comfort model (HistGradientBoosting) into MODEL_DIR/comfort."""
    from policies.comfort_gbdt import COMFORT_SUBDIR, DEFAULT_PARAMS, load_comfort_model, train_artifact

    target = (model_dir or default_model_dir()) / COMFORT_SUBDIR
    with Progress(TextColumn("[bold]comfort train[/]"), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=console, transient=False) as prog:
        task = prog.add_task("starting", total=None)
        train_artifact(target, params=DEFAULT_PARAMS, seed=seed, cv_folds=cv_folds,
                       progress=lambda msg: prog.update(task, description=msg))
    model = load_comfort_model(target)  # verify what was written
    cv = model.metadata.get("cv") or {}
    msg = f"saved {target}"
    if cv:
        msg += f"  ({cv['folds']}-fold CV MSE {cv['mse_mean']:.4f} ± {cv['mse_std']:.4f})"
    console.print(msg)
    console.print(f"sha256 {model.metadata['model_sha256']}")


@app.command("eval")
def eval_(
    json_path: Path = typer.Option(..., "--json", help="Write the comparison as JSON here."),
    plots_dir: Optional[Path] = typer.Option(
        None, "--plots-dir", help="Write model_comparison.png and mutual_information.png here."
    ),
    seeds: int = typer.Option(3, "--seeds", min=1, help="Number of CV seeds (0..N-1) to average."),
    folds: int = typer.Option(10, "--folds", min=2, help="CV folds."),
    models: Optional[str] = typer.Option(
        None, "--models", help="Comma-separated subset of: linear,svr,bayesian_ridge,mlp,gbr,hgb."
    ),
    data: Optional[Path] = typer.Option(
        None, "--data", help="Training CSV (default: the shipped RP-884 file)."
    ),
) -> None:
    """Compare regressors (k-fold CV MSE on the RP-884 votes) against Fanger's PMV."""
    from policies import comfort_gbdt as cg

    names = tuple(m.strip() for m in models.split(",")) if models else cg.MODEL_NAMES
    unknown = [m for m in names if m not in cg.MODEL_NAMES]
    if unknown:
        raise typer.BadParameter(
            f"unknown model(s) {unknown}; choose from {list(cg.MODEL_NAMES)}", param_hint="--models"
        )
    X, y, frame = cg.load_training_data(data or cg.DATA_PATH)
    seed_list = tuple(range(seeds))
    total = len(names) * len(seed_list) * folds + (len(cg.HGB_GRID) * 5 if "hgb" in names else 0)
    with Progress(TextColumn("[bold]comfort eval[/]"), TextColumn("{task.description}"), BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), console=console) as prog:
        task = prog.add_task("", total=total)

        def step(name: str, seed: int, fold: int) -> None:
            prog.update(task, advance=1, description=f"{name} seed {seed} fold {fold + 1}")

        result = cg.evaluate_models(X, y, seeds=seed_list, folds=folds, models=names, progress=step,
                                     db_pmv=frame["pmv"].to_numpy(dtype=float))
    if plots_dir is not None:
        result["plots"] = {
            "model_comparison": str(cg.plot_model_comparison(result, plots_dir / "model_comparison.png")),
            "mutual_information": str(
                cg.plot_mutual_information(result, plots_dir / "mutual_information.png")
            ),
        }
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")

    table = Table(
        title=f"{folds}-fold CV MSE on thermal sensation, {len(seed_list)} seeds, n={result['n_rows']}"
    )
    for col in ("model", "mse_mean", "mse_std", "note"):
        table.add_column(col)
    for name, row in result["models"].items():
        mark = " *" if name == result["best"] else ""
        table.add_row(
            row["label"] + mark, f"{row['mse_mean']:.4f}", f"{row['mse_std']:.4f}", row.get("note", "")
        )
    table.add_row("Fanger ISO PMV (no fit)", f"{result['fanger_pmv_mse']:.4f}", "", "")
    if "db_pmv_mse" in result:
        table.add_row("database's own PMV column", f"{result['db_pmv_mse']:.4f}", "", "")
    table.add_row("vote variance", f"{result['vote_variance']:.4f}", "", "")
    Console().print(table)
    console.print(f"wrote {json_path}")
