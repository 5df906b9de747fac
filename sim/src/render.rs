//! Pictures of a world: one frame as SVG or PNG, an episode as an animated GIF (plotters).
//!
//! A frame shows the obstacles (grey discs), the lidar rays of every agent that return something
//! (up to the return, faint red), the agents' bodies with a heading tick (green; crashed, frozen ones dark green;
//! disconnected ones are gone), the ideal formation fitted onto the actual one by the same
//! rotation and translation that define E(p, q) (hollow blue rings, one per agent, joined to its
//! agent), and the destination (gold) or, when it is out of view, a gold arrow toward it.
//! The view follows the team's centroid.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::formation::centroid;
use crate::world::World;

/// Pixel size of rendered frames.
pub const FRAME_SIZE: (u32, u32) = (720, 720);

const BACKGROUND: RGBColor = RGBColor(250, 250, 247);
const OBSTACLE: RGBColor = RGBColor(150, 150, 150);
const AGENT: RGBColor = RGBColor(46, 160, 67);
const FROZEN: RGBColor = RGBColor(25, 80, 35);
const SLOT: RGBColor = RGBColor(40, 90, 200);
const GOAL: RGBColor = RGBColor(214, 160, 20);
const RAY: RGBAColor = RGBAColor(220, 60, 60, 0.18);

/// World-to-pixel mapping of one frame.
struct View {
    centre: [f32; 2],
    half: f32,
    size: (u32, u32),
}

impl View {
    fn of(world: &World) -> Self {
        let p = world.active_positions();
        let c = if p.is_empty() {
            [0.0, 0.0]
        } else {
            centroid(&p)
        };
        let centre = [c[0] as f32, c[1] as f32];
        let spread = p
            .iter()
            .map(|q| ((q[0] - c[0]).hypot(q[1] - c[1])) as f32)
            .fold(0.0, f32::max);
        let ideal_radius = world
            .ideal()
            .map(|q| {
                q.points()
                    .iter()
                    .map(|s| s[0].hypot(s[1]) as f32)
                    .fold(0.0, f32::max)
            })
            .unwrap_or(0.0);
        let half = 1.3 * spread.max(ideal_radius) + 1.0;
        View {
            centre,
            half,
            size: FRAME_SIZE,
        }
    }

    fn px(&self, p: [f32; 2]) -> (i32, i32) {
        let s = self.size.0.min(self.size.1) as f32 / (2.0 * self.half);
        (
            (self.size.0 as f32 / 2.0 + (p[0] - self.centre[0]) * s).round() as i32,
            (self.size.1 as f32 / 2.0 - (p[1] - self.centre[1]) * s).round() as i32,
        )
    }

    fn contains(&self, p: [f32; 2]) -> bool {
        (p[0] - self.centre[0]).abs() <= self.half && (p[1] - self.centre[1]).abs() <= self.half
    }

    fn circle(&self, c: [f32; 2], r: f32) -> Vec<(i32, i32)> {
        (0..32)
            .map(|k| {
                let a = std::f32::consts::TAU * k as f32 / 32.0;
                self.px([c[0] + r * a.cos(), c[1] + r * a.sin()])
            })
            .collect()
    }
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    world: &World,
) -> std::result::Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    let view = View::of(world);
    let params = world.params();
    root.fill(&BACKGROUND).map_err(e)?;

    for c in world.obstacles() {
        if (c.centre[0] - view.centre[0]).abs() <= view.half + c.radius
            && (c.centre[1] - view.centre[1]).abs() <= view.half + c.radius
        {
            root.draw(&Polygon::new(
                view.circle(c.centre, c.radius),
                OBSTACLE.filled(),
            ))
            .map_err(e)?;
        }
    }

    let lidar = &params.lidar;
    for i in (0..world.agents()).filter(|&i| world.is_active(i)) {
        let (o, theta) = (world.centre(i), world.vehicle(i).theta);
        for (k, d) in world
            .scan(i)
            .into_iter()
            .enumerate()
            .filter(|&(_, d)| d < lidar.range())
        {
            let a = theta + lidar.bearing(k);
            let end = [o[0] + d * a.cos(), o[1] + d * a.sin()];
            root.draw(&PathElement::new(
                vec![view.px(o), view.px(end)],
                RAY.stroke_width(1),
            ))
            .map_err(e)?;
        }
    }

    let destination = world.destination();
    if view.contains(destination) {
        root.draw(&Polygon::new(view.circle(destination, 0.3), GOAL.filled()))
            .map_err(e)?;
    } else {
        let c = view.centre;
        let (dx, dy) = (destination[0] - c[0], destination[1] - c[1]);
        let d = dx.hypot(dy);
        let (ux, uy) = (dx / d, dy / d);
        let tip = [c[0] + 0.9 * view.half * ux, c[1] + 0.9 * view.half * uy];
        let back = 0.06 * view.half;
        let wing = |s: f32| [tip[0] - back * (ux - s * uy), tip[1] - back * (uy + s * ux)];
        root.draw(&Polygon::new(
            vec![view.px(tip), view.px(wing(0.6)), view.px(wing(-0.6))],
            GOAL.filled(),
        ))
        .map_err(e)?;
    }

    if let Some(ideal) = world.ideal() {
        let positions = world.active_positions();
        let fit = ideal.fit(&positions, params.error_options);
        // At least 1.5 % of the view's width, so the rings stay visible around small MPE agents.
        let ring = (1.3 * params.bounding_radius).max(0.03 * view.half);
        for (slot, agent) in fit.slots.iter().zip(&positions) {
            let s = [slot[0] as f32, slot[1] as f32];
            let mut outline = view.circle(s, ring);
            outline.push(outline[0]);
            root.draw(&PathElement::new(outline, SLOT.stroke_width(2)))
                .map_err(e)?;
            let a = [agent[0] as f32, agent[1] as f32];
            root.draw(&PathElement::new(
                vec![view.px(a), view.px(s)],
                SLOT.mix(0.5).stroke_width(1),
            ))
            .map_err(e)?;
        }
    }

    let [hl, hw] = params.half_extents;
    for i in (0..world.agents()).filter(|&i| world.is_active(i)) {
        let (c, theta) = (world.centre(i), world.vehicle(i).theta);
        let (s, co) = theta.sin_cos();
        let corner = |l: f32, w: f32| view.px([c[0] + l * co - w * s, c[1] + l * s + w * co]);
        let body = vec![
            corner(hl, hw),
            corner(-hl, hw),
            corner(-hl, -hw),
            corner(hl, -hw),
        ];
        let colour = if world.is_frozen(i) { FROZEN } else { AGENT };
        root.draw(&Polygon::new(body, colour.filled())).map_err(e)?;
        let nose = [c[0] + 2.0 * hl * co, c[1] + 2.0 * hl * s];
        root.draw(&PathElement::new(
            vec![view.px(c), view.px(nose)],
            colour.stroke_width(3),
        ))
        .map_err(e)?;
    }
    Ok(())
}

/// Writes the current frame of `world` to `path`: SVG for `.svg`, PNG otherwise.
pub fn save_frame(world: &World, path: &Path) -> Result<()> {
    let fail = |message: String| Error::Render {
        path: path.to_path_buf(),
        message,
    };
    let is_svg = path
        .extension()
        .is_some_and(|x| x.eq_ignore_ascii_case("svg"));
    if is_svg {
        let root = SVGBackend::new(path, FRAME_SIZE).into_drawing_area();
        draw(&root, world).map_err(fail)?;
        root.present().map_err(|x| fail(x.to_string()))
    } else {
        let root = BitMapBackend::new(path, FRAME_SIZE).into_drawing_area();
        draw(&root, world).map_err(fail)?;
        root.present().map_err(|x| fail(x.to_string()))
    }
}

/// The current frame of `world` as RGB pixels, row-major, [`FRAME_SIZE`] (height, width, 3).
pub fn frame_rgb(world: &World) -> Result<Vec<u8>> {
    let (w, h) = FRAME_SIZE;
    let mut pixels = vec![0; (w * h * 3) as usize];
    let fail = |message: String| Error::Render {
        path: PathBuf::from("<RGB frame>"),
        message,
    };
    {
        let root = BitMapBackend::with_buffer(&mut pixels, FRAME_SIZE).into_drawing_area();
        draw(&root, world).map_err(fail)?;
        root.present().map_err(|x| fail(x.to_string()))?;
    }
    Ok(pixels)
}

/// An animated GIF, one frame per [`GifRecorder::add_frame`].
pub struct GifRecorder {
    root: DrawingArea<BitMapBackend<'static>, Shift>,
    path: PathBuf,
}

impl GifRecorder {
    /// A GIF at `path` whose frames each show for `frame_ms` milliseconds.
    pub fn create(path: &Path, frame_ms: u32) -> Result<Self> {
        let backend =
            BitMapBackend::gif(path, FRAME_SIZE, frame_ms).map_err(|x| Error::Render {
                path: path.to_path_buf(),
                message: x.to_string(),
            })?;
        Ok(GifRecorder {
            root: backend.into_drawing_area(),
            path: path.to_path_buf(),
        })
    }

    /// Draws the world's current state as the next frame.
    pub fn add_frame(&mut self, world: &World) -> Result<()> {
        let fail = |message: String| Error::Render {
            path: self.path.clone(),
            message,
        };
        draw(&self.root, world).map_err(fail)?;
        self.root.present().map_err(|x| fail(x.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::WorldParams;
    use std::sync::Arc;

    #[test]
    fn an_rgb_frame_shows_the_background_and_every_agents_colour() {
        let params = Arc::new(WorldParams::new(crate::SimConfig::default()).unwrap());
        let world = World::new(params, 2, 3).unwrap();
        let pixels = frame_rgb(&world).unwrap();
        assert_eq!(pixels.len(), (FRAME_SIZE.0 * FRAME_SIZE.1 * 3) as usize);
        let rgb = |c: RGBColor| [c.0, c.1, c.2];
        let count = |colour: [u8; 3]| pixels.chunks_exact(3).filter(|p| *p == colour).count();
        assert_eq!(
            &pixels[..3],
            &rgb(BACKGROUND),
            "the top-left corner is background"
        );
        assert!(count(rgb(AGENT)) > 4 * 20, "four agents' bodies are drawn");
        assert!(
            count(rgb(GOAL)) > 0,
            "the destination, or the arrow toward it"
        );
    }
}
