//! `btfrig render` and `btfrig export`: parse, call the library, print what was written.

use std::path::PathBuf;

use anyhow::Context as _;

use btfrig::export::Format;
use btfrig::model::Light;
use btfrig::relight::io::{parse_lamp, ShapeSpec};
use btfrig::relight::{render_fit, Region, RenderRequest};

const RENDER_HELP: &str = "\
Render a fit's bases and weights under new lamps (the estimator's forward model, eq 1 and 2),
on the object itself or on another shape; with --region, a patch of the fitted weights is tiled
onto the shape (texture transfer). Values are linear 8-bit units like the fit's images; a lamp
of intensity 1 is as bright as the session's reference height.

--frame N adds the lamp of session frame N as the fit sees it (its commanded position through
the fitted calibration, its height's eta). Alone on the object, it also prints the RMS against
the frame as measured (over the observations the fit would use), and --compare writes the
measured | rendered | difference strip (difference = 128 + 4 (rendered - measured)).

Examples:
    btfrig render fits/pot1 --light 0,-400,300 --out relit.png
    btfrig render fits/pot1 --light 300,-300,200 --light -300,-300,200,0.5 --shape sphere --out s.png
    btfrig render fits/pot1 --light 0,-400,300 --shape bumps --region 100,80,140,120 --out b.png
    btfrig render fits/pot1 --frame 17 --out f17.png --compare f17_strip.png";

/// Arguments of `btfrig render`.
#[derive(Debug, clap::Args)]
#[command(long_about = RENDER_HELP)]
pub struct RenderArgs {
    /// The fit's output directory (report.json, weights.npy, distance.npy).
    pub fit: PathBuf,
    /// A lamp `X,Y,Z[,INTENSITY]` in the object frame (mm); repeatable.
    #[arg(long = "light", value_name = "X,Y,Z", value_parser = parse_lamp, allow_hyphen_values = true)]
    pub lights: Vec<Light>,
    /// Add the lamp of this session frame (plan index) as fitted.
    #[arg(long, value_name = "INDEX")]
    pub frame: Option<usize>,
    /// The shape: object, sphere, plane, bumps, or a DEPTH.npy of distances along the fit
    /// camera's rays (float32 [height, width], NaN = none; a fit's distance.npy is one).
    #[arg(long, value_name = "SHAPE", default_value = "object", value_parser = ShapeSpec::parse)]
    pub shape: ShapeSpec,
    /// Texture transfer: tile the fitted weights of pixels x0 <= u < x1, y0 <= v < y1 onto the
    /// shape (default on a shape other than the object: the largest fitted square at the
    /// object's centre).
    #[arg(long, value_name = "x0,y0,x1,y1", value_parser = Region::parse)]
    pub region: Option<Region>,
    /// The PNG to write.
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
    /// With --frame alone on the object: the measured | rendered | difference strip.
    #[arg(long, value_name = "PNG")]
    pub compare: Option<PathBuf>,
    /// The fitted session, if not where report.json says.
    #[arg(long, value_name = "DIR")]
    pub session: Option<PathBuf>,
}

pub fn render(args: RenderArgs) -> anyhow::Result<()> {
    let req = RenderRequest {
        fit: args.fit.clone(),
        session: args.session,
        lamps: args.lights,
        frame: args.frame,
        shape: args.shape,
        region: args.region,
        out: args.out.clone(),
        compare: args.compare.clone(),
    };
    let outcome =
        render_fit(&req).with_context(|| format!("rendering the fit {}", args.fit.display()))?;
    let mut text = format!(
        "wrote {} ({} lit pixels, {} lamp{})\n",
        args.out.display(),
        outcome.lit_pixels,
        outcome.lamps.len(),
        if outcome.lamps.len() == 1 { "" } else { "s" }
    );
    if let Some(r) = outcome.region {
        text += &format!(
            "texture: pixels {},{},{},{} tiled ({} texels without weights filled)\n",
            r.x0, r.y0, r.x1, r.y1, outcome.filled_texels
        );
    }
    if let Some(c) = outcome.comparison {
        text += &format!(
            "frame {}: rms {:.3} against the measured frame over {} observations\n",
            c.frame, c.rms, c.observations
        );
        if let Some(path) = &args.compare {
            text += &format!("wrote {}\n", path.display());
        }
    }
    print!("{text}");
    Ok(())
}

/// Arguments of `btfrig export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The fit's output directory (report.json, weights.npy, distance.npy).
    pub fit: PathBuf,
    /// gltf: model.gltf + model.bin + PBR textures (mesh from the distances, normal map);
    /// ply: model.ply (coloured points with normals); png-maps: albedo, specular, roughness
    /// and normal maps in the fit's image layout. The mapping is in docs/export.md.
    #[arg(long, value_enum)]
    pub format: FormatArg,
    /// Output directory (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The fitted session, if not where report.json says.
    #[arg(long, value_name = "DIR")]
    pub session: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    Gltf,
    Ply,
    PngMaps,
}

pub fn export(args: ExportArgs) -> anyhow::Result<()> {
    let format = match args.format {
        FormatArg::Gltf => Format::Gltf,
        FormatArg::Ply => Format::Ply,
        FormatArg::PngMaps => Format::PngMaps,
    };
    let fitted = btfrig::fitted::open(&args.fit, args.session.as_deref())
        .with_context(|| format!("reading the fit {}", args.fit.display()))?;
    let files = btfrig::export::export(&fitted, format, &args.out)
        .with_context(|| format!("exporting into {}", args.out.display()))?;
    for f in files {
        println!("wrote {}", args.out.join(f).display());
    }
    Ok(())
}
