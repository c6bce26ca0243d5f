//! Place databases and localization data sets: database blobs, data sets on
//! disk, recall evaluation, drives run through the sequence filter, and the
//! library side of the `db` subcommands (one module each, their entry points
//! re-exported here).

pub mod blob;
pub mod build;
pub mod dataset;
pub mod drive;
pub mod evaluate;
pub mod localize;
pub mod query;
pub mod recall;
pub mod shared;

pub use build::{build, BuildOptions};
pub use evaluate::{evaluate, render_eval, EvalOptions, EvalReport};
pub use localize::{localize, render_localize, LocalizeOptions, LocalizeReport};
pub use query::{query, render_query, QueryResult};
