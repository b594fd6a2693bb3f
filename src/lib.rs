//! ridematch: learning *when* to run batched matching for ride-hailing and ride-pooling.
//!
//! The offline core (`--no-default-features`) has no ROS, torch, clap, progress-bar or plotting
//! dependency. Feature `ros` adds the nodes (DDS), `rl` the trainer (libtorch), and `cli` the
//! binary's command line, progress bars and figures; the library itself never uses clap (its
//! enums that a command line offers list their values in `CHOICES`, see `choices!`).
//!
//! The modules are folders by concern in layers, each using only its own folder and the layers
//! below: `data` and `matching` at the bottom, then `policy` (what a timing policy sees and
//! decides), `sim` (city, demand, world, metrics, scenarios), `rl` and `protocol`, `bag`, `eval`
//! and `machine` (the nodes as state machines), and `ros` (the DDS shells). docs/ARCHITECTURE.md
//! has the picture and the one table of every module; `tests/layout.rs` holds the tree to both.
//!
//! The matchers are plain generic functions over any location type and distance:
//!
//! ```
//! use ridematch::matching::{solve_batch, MatchParams, Mode};
//! // Points on a line, metres; two requests (origin, destination) and two idle drivers.
//! let requests = [(0.0, 500.0), (1000.0, 1200.0)];
//! let drivers = [900.0, 100.0];
//! let out = solve_batch(&MatchParams::new(Mode::Hailing), &requests, &drivers, |a: &f64, b: &f64| (a - b).abs()).unwrap();
//! assert_eq!(out.dispatches.len(), 2);
//! // Optimal: driver at 100 m → request at 0 m, driver at 900 m → request at 1000 m: 200 m in all.
//! assert!((out.f_pick_s - 200.0 / (40.0 / 3.6)).abs() < 1e-9);
//! ```

/// Declares a plain enum whose values each have a name (as flags, scenario files and JSON spell
/// them) and a line of help (the variant's doc comment), and `Self::CHOICES`, every value with its
/// name and help: what a command line offers as possible values (the binary turns them into
/// clap's), so the library needs no clap. `default = Variant;` after the enum implements
/// `Default`. The names must be serde's spelling of the values (a test checks).
macro_rules! choices {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident {
            $( $(#[doc = $doc:literal])* $variant:ident = $text:literal ),+ $(,)?
        }
        $(default = $default:ident;)?
    ) => {
        $(#[$meta])*
        $vis enum $name {
            $( $(#[doc = $doc])* $variant ),+
        }

        impl $name {
            /// Every value, with its name and its help (its doc comment; empty when it has none).
            pub const CHOICES: &'static [($name, &'static str, &'static str)] =
                &[ $( ($name::$variant, $text, concat!($($doc),*)) ),+ ];
        }

        $(
            impl Default for $name {
                fn default() -> Self {
                    $name::$default
                }
            }
        )?
    };
}

pub mod bag;
pub mod data;
pub mod eval;
pub mod live;
pub mod machine;
pub mod matching;
pub mod policy;
pub mod protocol;
pub mod rl;
#[cfg(feature = "ros")]
pub mod ros;
pub mod sim;
