//! What an experiment ends with, from plain numbers: `results.csv` (one row per domain, seed
//! and arm), `table1.md` (the paper's Table 1 layout, mean ± std over seeds, the paper's
//! figures beside ours) and the paper's Figures 3, 4 and 5 as PNGs drawn with plotters, the
//! font (DejaVu Sans) inside the binary.

mod plot;
mod table;
pub mod tfevents;

pub use plot::{fig3, fig4, fig5, skill_checks, Curve, Heatmap, Panel, PlotError};
pub use table::{
    arm_label, csv, interquartile_mean, iqm, mean_std, summary_csv, table1, ArmRow, Iqm, MeanStd,
    OracleRow,
};
