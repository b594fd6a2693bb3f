//! `ridematch map`: one tick of a recorded episode drawn on the road network, as SVG or PNG — the
//! same view (`ridematch::protocol::mapview`) the recorder writes into every bag as `/ride/map` for
//! Foxglove's Map panel.

use anyhow::{ensure, Context, Result};
use plotters::prelude::*;
use ridematch::data;
use ridematch::data::RoadData;
use ridematch::eval::replay::Recording;
use ridematch::protocol::mapview::{MapView, Snapshot, LAYERS, MATCH_COLOUR};
use std::path::Path;
use std::path::PathBuf;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 1200;

fn colour(hex: &str) -> RGBColor {
    let v = u32::from_str_radix(hex.trim_start_matches('#'), 16).unwrap_or(0);
    RGBColor((v >> 16) as u8, (v >> 8) as u8, v as u8)
}

/// The map of `tick` rebuilt from the recording's requests, driver states and events.
pub fn snapshot(rec: &Recording, tick: u32) -> Result<Snapshot> {
    let last = rec.ticks.iter().map(|t| t.tick).max().unwrap_or(0);
    ensure!(
        tick <= last,
        "the recording ends at tick {last}; --tick {tick} is past it"
    );
    let mut view = MapView::new();
    rec.requests.iter().for_each(|r| view.request(r));
    rec.driver_states.iter().for_each(|d| view.driver(d));
    rec.events.iter().for_each(|e| view.event(e));
    Ok(view.render(tick).expect("a fresh view renders any tick"))
}

/// Draws `snap` over the road network into an SVG document.
fn svg(snap: &Snapshot, roads: &RoadData, title: &str) -> Result<String> {
    let lat0 = roads.nodes.iter().map(|n| n.lat).sum::<f64>() / roads.nodes.len().max(1) as f64;
    let kx = lat0.to_radians().cos(); // equirectangular: a degree of longitude is shorter
    let xs = || roads.nodes.iter().map(|n| n.lon * kx);
    let ys = || roads.nodes.iter().map(|n| n.lat);
    let (x0, x1) = (xs().fold(f64::MAX, f64::min), xs().fold(f64::MIN, f64::max));
    let (y0, y1) = (ys().fold(f64::MAX, f64::min), ys().fold(f64::MIN, f64::max));
    let pad = 0.004;
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .build_cartesian_2d(x0 - pad..x1 + pad, y0 - pad..y1 + pad)?;
        let road = RGBColor(200, 200, 200);
        chart.draw_series(roads.edges.iter().map(|e| {
            let (a, b) = (&roads.nodes[e.from as usize], &roads.nodes[e.to as usize]);
            PathElement::new(
                vec![(a.lon * kx, a.lat), (b.lon * kx, b.lat)],
                road.stroke_width(1),
            )
        }))?;
        let lines = colour(MATCH_COLOUR);
        chart
            .draw_series(snap.matches.iter().map(|&((a, b), (c, d))| {
                PathElement::new(vec![(a * kx, b), (c * kx, d)], lines.stroke_width(2))
            }))?
            .label(format!(
                "matched at t = {} s ({})",
                snap.tick,
                snap.matches.len()
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], lines.stroke_width(2))
            });
        for ((name, hex, radius), points) in LAYERS.iter().zip(&snap.layers) {
            let c = colour(hex);
            let r = *radius as i32;
            chart
                .draw_series(
                    points
                        .iter()
                        .map(|&(x, y)| Circle::new((x * kx, y), r, c.mix(0.85).filled())),
                )?
                .label(format!("{name} ({})", points.len()))
                .legend(move |(x, y)| Circle::new((x + 9, y), 4, c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font(("sans-serif", 16))
            .draw()?;
        root.present()?;
    }
    Ok(out)
}

/// Writes the map of `tick` of the bag to `out` (`.svg`, or `.png` rasterised with resvg and the
/// system's fonts).
pub fn write_map(bag: &Path, tick: u32, out: &Path, data: &Path) -> Result<()> {
    let rec = Recording::from_bag(bag)?;
    let roads = RoadData::load(data)?;
    let episode = rec.episode()?;
    ensure!(
        episode.road_nodes as usize == roads.nodes.len(),
        "the bag was recorded on {} road nodes, {} has {}",
        episode.road_nodes,
        data.display(),
        roads.nodes.len()
    );
    let snap = snapshot(&rec, tick)?;
    let title = format!(
        "{} · ride-{} · t = {} s",
        episode.run_id, episode.mode, tick
    );
    let text = svg(&snap, &roads, &title)?;
    match out.extension().and_then(|e| e.to_str()) {
        Some("svg") => std::fs::write(out, text)?,
        Some("png") => {
            use resvg::{tiny_skia, usvg};
            let mut opt = usvg::Options::default();
            let fonts = opt.fontdb_mut();
            fonts.load_system_fonts();
            // plotters asks for the generic `sans-serif`; map it to a family the system has.
            let families: Vec<String> = fonts
                .faces()
                .flat_map(|f| f.families.iter().map(|(n, _)| n.clone()))
                .collect();
            if let Some(f) = ["DejaVu Sans", "Liberation Sans", "Noto Sans", "Arial"]
                .iter()
                .find(|f| families.iter().any(|n| n == *f))
            {
                fonts.set_sans_serif_family(*f);
            }
            let tree = usvg::Tree::from_str(&text, &opt).context("the drawn SVG does not parse")?;
            let size = tree.size().to_int_size();
            let mut pixmap =
                tiny_skia::Pixmap::new(size.width(), size.height()).context("empty image")?;
            resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
            pixmap.save_png(out)?;
        }
        _ => anyhow::bail!("--out must end in .svg or .png: {}", out.display()),
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct MapArgs {
    /// Bag directory (or its .mcap file) to draw from.
    #[arg(long)]
    pub bag: PathBuf,
    /// The tick (simulated second) to draw.
    #[arg(long)]
    pub tick: u32,
    /// Output file, `.svg` or `.png`.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

pub fn run(args: MapArgs) -> Result<()> {
    write_map(&args.bag, args.tick, &args.out, &args.data)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
