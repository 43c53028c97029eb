//! Plots as PNG and SVG (t-SNE maps as PNG only) with `plotters`. Text uses the DejaVu Sans embedded in the
//! binary (ab_glyph), so nothing depends on the machine's fonts.

pub mod curves;
pub mod lines;
pub mod scatter;

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Once;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
pub const FAMILY: &str = "sans-serif";

/// Tableau's 10 categorical colours: distinct for the usual handful of methods or tasks.
const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

pub fn color(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// A picture that can be drawn on any backend, so one description yields both files.
pub trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>;
}

/// Backend errors borrow from the backend, so they become text here.
pub(crate) fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("plotting: {e}")
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the embedded DejaVu Sans is a valid font"));
    });
}

/// Writes `<stem>.png` and `<stem>.svg`; returns both paths.
pub fn save(fig: &impl Figure, stem: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let png = save_png(fig, stem)?;
    let svg = PathBuf::from(format!("{}.svg", stem.display()));
    {
        let root = SVGBackend::new(&svg, fig.size()).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        fig.draw(&root)?;
        root.present().map_err(err)?;
    }
    Ok(vec![png, svg])
}

/// Writes `<stem>.png` alone, for pictures whose SVG would only be heavier (a scatter of every frame is one SVG
/// element per point); returns its path.
pub fn save_png(fig: &impl Figure, stem: &Path) -> anyhow::Result<PathBuf> {
    register_font();
    let png = PathBuf::from(format!("{}.png", stem.display()));
    let (width, height) = fig.size();
    let mut pixels = vec![0u8; 3 * width as usize * height as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        fig.draw(&root)?;
        root.present().map_err(err)?;
    }
    write_png(&png, &pixels, width, height)?;
    Ok(png)
}

/// RGB pixels as a PNG at zlib's best level with a filter chosen per row: about a third of the bytes of
/// plotters' own PNG writer for the same pixels (plots are filed with every result, and travel with each GPU call).
fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> anyhow::Result<()> {
    let file = std::fs::File::create(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Best);
    encoder.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
    let mut writer = encoder.write_header().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    writer.write_image_data(rgb).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    writer.finish().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(())
}

/// A name safe in any file system: letters, digits, '-', '_' and '.', everything else '_'.
pub fn file_name(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A line chart with text, the kind of picture the report draws.
    struct Chart;

    impl Figure for Chart {
        fn size(&self) -> (u32, u32) {
            (400, 250)
        }

        fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()> {
            let mut chart = ChartBuilder::on(root)
                .caption("loss", (FAMILY, 18))
                .x_label_area_size(30)
                .y_label_area_size(40)
                .build_cartesian_2d(0f64..10.0, 0f64..1.0)
                .map_err(err)?;
            chart.configure_mesh().draw().map_err(err)?;
            let curve = (0..100).map(|i| (i as f64 / 10.0, 1.0 / (1.0 + i as f64 / 10.0)));
            chart.draw_series(LineSeries::new(curve, &color(0))).map_err(err)?;
            Ok(())
        }
    }

    fn decode(path: &Path) -> (png::OutputInfo, Vec<u8>) {
        let mut reader = png::Decoder::new(std::fs::File::open(path).unwrap()).read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut pixels).unwrap();
        pixels.truncate(info.buffer_size());
        (info, pixels)
    }

    #[test]
    fn the_png_holds_the_pixels_plotters_writes_in_fewer_bytes() {
        register_font();
        let dir = tempfile::tempdir().unwrap();
        let files = save(&Chart, &dir.path().join("chart")).unwrap();
        assert_eq!(files, [dir.path().join("chart.png"), dir.path().join("chart.svg")]);
        // plotters' own PNG writer, the reference for the pixels.
        let theirs = dir.path().join("plotters.png");
        {
            let root = BitMapBackend::new(&theirs, Chart.size()).into_drawing_area();
            root.fill(&WHITE).unwrap();
            Chart.draw(&root).unwrap();
            root.present().unwrap();
        }
        let (info, pixels) = decode(&files[0]);
        let (their_info, their_pixels) = decode(&theirs);
        assert_eq!((info.width, info.height, info.color_type), (400, 250, png::ColorType::Rgb));
        assert_eq!((their_info.width, their_info.height), (400, 250));
        assert!(pixels == their_pixels, "the same picture");
        assert!(pixels.iter().any(|&v| v < 128), "something was drawn");
        let size = |p: &Path| std::fs::metadata(p).unwrap().len();
        assert!(size(&files[0]) < size(&theirs), "{} against plotters' {}", size(&files[0]), size(&theirs));
    }
}
