"""The per-preset summary of docs/solvers.md from docs/bench/scenes_{draft,standard,reference}.md.

    python benchmarks/preset_summary.py

For each preset and kind of scene, the largest estimated relative error of each event
measure over the group's scenes and the longest single run of the group (as written by
``stzfield bench --scenes --preset NAME -o docs/bench``). Prints markdown rows.
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {
    "homogeneous (paper Figs. 3, 4) (4)": ["paper_fig3_p45", "paper_fig3_p50",
                                           "paper_fig4_unvibrated", "paper_fig4_vibrated"],
    "shear bands (4)": ["shear_band_seeded", "shear_band_noise", "shear_band_h1mm",
                        "shear_band_thin"],
    "depth vibration (L ≥ 0.2 mm) (4)": ["vibration_both_walls_L0.2mm", "vibration_bottom_L0.2mm",
                                         "vibration_bottom_L1.0mm", "vibration_uniform"],
}
COLS = ["time", "peak_mu", "stress_drop", "peak_slip_rate", "duration", "band_width"]


def rows_of(text):
    rows, head = {}, None
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| scene |"):
            head = cells
        elif head and line.startswith("| ") and not line.startswith("|---"):
            rows[cells[0]] = dict(zip(head, cells))
    return rows


def main():
    for preset in ("draft", "standard", "reference"):
        rows = rows_of((ROOT / "docs" / "bench" / f"scenes_{preset}.md").read_text())
        for group, names in GROUPS.items():
            have = [rows[n] for n in names if n in rows]
            cells = []
            for c in COLS:
                num = [float(r[c]) for r in have if r[c] not in ("—", "")]
                cells.append(f"{max(num):.1e}" if num else "—")
            run = max(float(r["run [s]"]) for r in have)
            print(f"| `{preset}` | {group} | " + " | ".join(cells) + f" | {run:.2f} |")


if __name__ == "__main__":
    main()
