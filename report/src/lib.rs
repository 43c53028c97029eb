//! Reports from run directories (layout in README.md): the paper's success table as markdown and CSV, stage
//! wall times, how the failed episodes ended, success and loss plots, a linear probe of the state from encoder
//! features and their t-SNE.

pub mod cli;
pub mod csv;
pub mod discover;
pub mod error;
pub mod failures;
pub mod features;
pub mod jsonl;
pub mod markdown;
pub mod plots;
pub mod probe;
pub mod probes;
pub mod report;
pub mod run;
pub mod scores;
pub mod success;
pub mod summary;
pub mod table;
pub mod tsne;
pub mod walltime;

pub use error::ReportError;
pub use features::Features;
pub use report::{load_runs, load_runs_with_unfinished, write, FeatureResult, Options, Report};
pub use run::{Eval, MetricRow, Run};
pub use scores::{Metric, Scores};
pub use summary::{Difficulty, Summary};
pub use table::{Cell, Table};
